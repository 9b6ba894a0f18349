// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/lattice/FaceMasks.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

namespace tsvdb {
namespace lattice {

namespace {
inline size_t wordsFor(int32_t n) { return (size_t(n) + 64) / 64; } // bits 0 .. n
} // namespace

size_t FaceMasks::bytesFor(const IntBox& domain)
{
    const Coord e = domain.extent();
    size_t bytes = 0;
    for (int a = 0; a < 3; ++a) {
        const int p = lowOther(a), q = highOther(a);
        bytes += (size_t(e[p]) + 1) * (size_t(e[q]) + 1) * wordsFor(e[a]) * sizeof(uint64_t);
    }
    return bytes;
}

FaceMasks::FaceMasks(const LeafLocator& loc, bool threaded)
{
    if (!loc.mMapped) throw ValueError("FaceMasks: the leaf locator has no leaf-size maps");
    const int L = loc.mLog2Root;
    const int32_t R = int32_t(1) << L;
    const size_t rc[3] = {size_t(loc.mRootCounts[0]), size_t(loc.mRootCounts[1]), size_t(loc.mRootCounts[2])};
    for (int a = 0; a < 3; ++a) mSize[size_t(a)] = int32_t(rc[a]) * R;
    const size_t vol = size_t(1) << (3 * L);
    for (int a = 0; a < 3; ++a) {
        const int p = lowOther(a), q = highOther(a);
        const int32_t n = mSize[size_t(a)], np = mSize[size_t(p)], nq = mSize[size_t(q)];
        const size_t words = wordsFor(n);
        mWords[size_t(a)] = words;
        // Column masks, (cp, cq) with cq fastest. A task takes the roots of a range of root
        // coordinates along p: its columns are its own.
        std::vector<uint64_t> cols(size_t(np) * size_t(nq) * words, 0);
        util::forRange(rc[p], threaded, 1, [&](size_t b, size_t e) {
            for (size_t rp = b; rp < e; ++rp)
                for (size_t rq = 0; rq < rc[q]; ++rq)
                    for (size_t ra = 0; ra < rc[a]; ++ra) {
                        size_t r3[3];
                        r3[a] = ra;
                        r3[p] = rp;
                        r3[q] = rq;
                        const size_t root = (r3[0] * rc[1] + r3[1]) * rc[2] + r3[2];
                        const int32_t at = loc.mRootAt[root];
                        const int32_t base = int32_t(ra) * R; // the root's segment of a column: one word
                        const size_t w = size_t(base) >> 6;
                        const int sh = base & 63;
                        if (at < 0) { // one leaf size s: its leaves start every s
                            const int32_t s = int32_t(1) << (-1 - at);
                            uint64_t pattern = 0;
                            for (int32_t k = 0; k < R; k += s) pattern |= uint64_t(1) << k;
                            pattern <<= sh;
                            for (int32_t up = 0; up < R; ++up) {
                                uint64_t* c = cols.data() + (size_t(int32_t(rp) * R + up) * size_t(nq) +
                                                             size_t(int32_t(rq) * R)) * words + w;
                                for (int32_t uq = 0; uq < R; ++uq, c += words) *c |= pattern;
                            }
                            continue;
                        }
                        // A refined root: a voxel starts its leaf along a where its coordinate
                        // is a multiple of the leaf's edge (leaves are aligned to it).
                        const uint8_t* map = loc.mLevels.data() + size_t(at) * vol;
                        for (int32_t up = 0; up < R; ++up)
                            for (int32_t uq = 0; uq < R; ++uq) {
                                uint64_t bits = 0;
                                for (int32_t ua = 0; ua < R; ++ua) {
                                    int32_t v[3];
                                    v[a] = ua;
                                    v[p] = up;
                                    v[q] = uq;
                                    const int lg = map[(size_t(v[0]) << L | size_t(v[1])) << L | size_t(v[2])];
                                    if ((ua & ((int32_t(1) << lg) - 1)) == 0) bits |= uint64_t(1) << ua;
                                }
                                cols[(size_t(int32_t(rp) * R + up) * size_t(nq) + size_t(int32_t(rq) * R + uq)) * words +
                                     w] |= bits << sh;
                            }
                    }
            // The domain's upper face ends every column.
            for (size_t cp = b * size_t(R); cp < e * size_t(R); ++cp)
                for (size_t cq = 0; cq < size_t(nq); ++cq)
                    cols[(cp * size_t(nq) + cq) * words + (size_t(n) >> 6)] |= uint64_t(1) << (n & 63);
        });
        // Line (i, j) touches the columns (i - 1 .. i, j - 1 .. j) inside the domain.
        std::vector<uint64_t>& lines = mLines[size_t(a)];
        lines.assign((size_t(np) + 1) * (size_t(nq) + 1) * words, 0);
        util::forRange(size_t(np) + 1, threaded, 8, [&](size_t b, size_t e) {
            for (size_t i = b; i < e; ++i)
                for (size_t j = 0; j <= size_t(nq); ++j) {
                    uint64_t* out = lines.data() + (i * (size_t(nq) + 1) + j) * words;
                    for (size_t ci = i ? i - 1 : 0; ci <= std::min(i, size_t(np) - 1); ++ci)
                        for (size_t cj = j ? j - 1 : 0; cj <= std::min(j, size_t(nq) - 1); ++cj) {
                            const uint64_t* c = cols.data() + (ci * size_t(nq) + cj) * words;
                            for (size_t k = 0; k < words; ++k) out[k] |= c[k];
                        }
                }
        });
    }
}

} // namespace lattice
} // namespace tsvdb
