// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/ControlCoding.h>

#include <tsvdb/Exception.h>
#include <tsvdb/io/Varint.h>
#include <tsvdb/util/Parallel.h>

#include <tbb/task_arena.h>

#include <zstd.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <memory>
#include <unordered_map>

namespace tsvdb {
namespace io {

namespace {

constexpr int kContexts = 16;
constexpr uint8_t kEscape = 255;
/// |k| bound: values stay exact in double and predictions cannot overflow.
constexpr int64_t kMaxMagnitude = int64_t(1) << 52;

using detail::unzigzag;
using detail::zigzag;

/// floor(a / b) for b > 0.
int64_t floorDiv(int64_t a, int64_t b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }

int bitLength(uint64_t v) { return v ? 64 - __builtin_clzll(v) : 0; }

/// Position of an anchor relative to the lattice origin, from its key (TLattice::anchorKeys).
struct Rel {
    uint32_t x, y, z;
    bool real;
    explicit Rel(uint64_t key)
    {
        constexpr int b = lattice::TLattice::kAnchorKeyBits;
        constexpr uint64_t mask = (uint64_t(1) << b) - 1;
        const uint64_t vk = key >> 5;
        x = uint32_t(vk >> (2 * b));
        y = uint32_t((vk >> b) & mask);
        z = uint32_t(vk & mask);
        real = (key & 31) == lattice::TLattice::kRealAnchorCode;
    }
};

/// What the sweep reads of a lattice: its anchor keys (ascending), domain and root size.
struct KeyLayout {
    const std::vector<uint64_t>* keys;
    lattice::IntBox domain;
    int32_t rootSize;
    explicit KeyLayout(const lattice::TLattice& lat) : keys(&lat.anchorKeys()), domain(lat.domain()), rootSize(lat.rootSize()) {}
    KeyLayout(const std::vector<uint64_t>* k, const lattice::IntBox& d, int32_t r) : keys(k), domain(d), rootSize(r) {}
};

/// The control values of one x plane of a grid (spacing 2^shift in y and z), each with the
/// number of the plane that wrote it, so that a buffer is reused without clearing. Dense
/// unless the plane would be far larger than the lattice (a huge root with little refinement,
/// as only a crafted file has): then a hash map of the entries present.
template <int CH> class Plane {
public:
    struct Entry {
        int64_t v[CH];
        uint32_t plane;
    };
    /// @a maxDense: the most entries held densely.
    void reset(int shift, const lattice::Coord& extent, size_t maxDense)
    {
        mShift = shift;
        mDimZ = (uint32_t(extent[2]) >> shift) + 1;
        const size_t dimY = (uint32_t(extent[1]) >> shift) + 1;
        mSparse = dimY > maxDense / mDimZ;
        mMap.clear();
        if (mSparse) std::vector<Entry>().swap(mEntries);
        else mEntries.assign(dimY * mDimZ, Entry{{}, 0});
        mPlane = UINT32_MAX; // matches no entry until begin()
    }
    /// Begin plane number @a plane (>= 1); entries of earlier planes read as absent.
    void begin(uint32_t plane)
    {
        mPlane = plane;
        mMap.clear();
    }
    size_t slot(uint32_t y, uint32_t z) const { return size_t(y >> mShift) * mDimZ + (z >> mShift); }
    void put(size_t s, const int64_t* v)
    {
        Entry& e = mSparse ? mMap[s] : mEntries[s];
        e.plane = mPlane;
        for (int c = 0; c < CH; ++c) e.v[c] = v[c];
    }
    const int64_t* get(size_t s) const
    {
        if (mSparse) {
            const auto it = mMap.find(s);
            return it == mMap.end() ? nullptr : it->second.v;
        }
        return mEntries[s].plane == mPlane ? mEntries[s].v : nullptr;
    }
    size_t dimZ() const { return mDimZ; }

private:
    int mShift = 0;
    uint32_t mDimZ = 1;
    uint32_t mPlane = 0;
    bool mSparse = false;
    std::vector<Entry> mEntries;
    std::unordered_map<size_t, Entry> mMap;
};

/// The rounded mean of @a count values (floor((2 sum + count) / (2 count))) per channel, and
/// the context class of their spread.
template <int CH> inline void meanOf(const int64_t* const* src, int count, int64_t* pred, int* ctx)
{
    for (int c = 0; c < CH; ++c) {
        if (count == 0) {
            pred[c] = 0;
            ctx[c] = 0;
            continue;
        }
        int64_t sum = 0, lo = INT64_MAX, hi = INT64_MIN;
        for (int s = 0; s < count; ++s) {
            const int64_t v = src[s][c];
            sum += v;
            lo = std::min(lo, v);
            hi = std::max(hi, v);
        }
        // count is a power of two in a valid lattice: then the division is a shift
        pred[c] = (count & (count - 1)) == 0 ? (2 * sum + count) >> (__builtin_ctz(unsigned(count)) + 1)
                                             : floorDiv(2 * sum + count, 2 * int64_t(count));
        ctx[c] = std::min(kContexts - 1, bitLength(uint64_t(hi - lo)));
    }
}

/// How many chunks of x planes a level of @a count anchors is split into: one (the serial
/// sweep) unless the level is large enough for its chunks to pay. The coded bytes and the
/// decoded values do not depend on it.
size_t levelChunks(size_t count, bool threaded)
{
    if (!threaded || count < (size_t(1) << 16)) return 1;
    const size_t threads = size_t(std::max(1, tbb::this_task_arena::max_concurrency()));
    return std::min(4 * threads, count >> 14);
}

/// A chunk of one level's anchors with their predictions, for a sink that takes a level at once.
template <int CH> struct ChunkPredictions {
    std::vector<uint32_t> idx;
    std::vector<int64_t> pred; ///< [r * CH + c]
    std::vector<uint8_t> ctx;  ///< [r * CH + c]
};

/// Visit every anchor in the coding order with its prediction and context per channel, from
/// the values @a k of the anchors visited before it. The @a sink takes them in order:
/// sink.one(i, pred, ctx) for one anchor, which sets k[i * CH + c] (the decoder from the
/// symbols; the encoder has them already), or, for a level split into sink.chunks(count) > 1
/// chunks, sink.many(chunks) for all the level's anchors at once, the chunks in order.
///
/// The order: the root corners, then each finer level, then the phantoms; within each, by
/// anchor index (x, then y, then z). A level's anchors are visited x plane by x plane: the
/// coarser anchors of the planes that hold their parents are copied into dense y-z planes of
/// the parents' spacing, so every parent is one array lookup and every access moves forward
/// through memory. A level's anchors depend only on coarser ones, so its chunks (ranges of x
/// planes, each with its own two planes) are predicted in parallel.
template <int CH, typename Sink>
void sweepChannels(const KeyLayout& lat, Predictor predictor, const int64_t* k, Sink& sink)
{
    const std::vector<uint64_t>& keys = *lat.keys;
    const size_t n = keys.size();
    constexpr size_t ch = size_t(CH);
    const lattice::Coord extent = lat.domain.extent();
    int maxLevel = 0;
    while ((1 << (maxLevel + 1)) <= lat.rootSize) ++maxLevel;
    // runStart[x]: the first anchor whose relative x is >= x
    // level[i]: the largest power 2^l (up to the root size) dividing all coordinates of
    // anchor i, or -1 for a phantom; one byte per anchor for the scans below.
    std::vector<size_t> runStart(size_t(extent[0]) + 2, n);
    std::vector<int8_t> level(n);
    std::vector<size_t> perLevel(size_t(maxLevel) + 2, 0); // [l + 1]: anchors of level l
    for (size_t i = n; i-- > 0;) {
        const Rel a(keys[i]);
        runStart[a.x] = i;
        const uint32_t c = a.x | a.y | a.z;
        level[i] = int8_t(!a.real ? -1 : c ? std::min(maxLevel, __builtin_ctz(c)) : maxLevel);
        ++perLevel[size_t(level[i] + 1)];
    }
    for (size_t x = size_t(extent[0]) + 1; x-- > 0;) runStart[x] = std::min(runStart[x], runStart[x + 1]);
    const bool parents = predictor == Predictor::Parents;
    const size_t maxDense = 4 * n + (size_t(1) << 16);
    int64_t pred[3];
    int ctx[3];
    const int64_t* src[8];
    const int zeroCtx[3] = {0, 0, 0};
    const int64_t zeroPred[3] = {0, 0, 0};

    // The root corners, each predicted by the previous one along x, else y, else z.
    {
        const uint32_t r = uint32_t(1) << maxLevel;
        Plane<CH> planes[2];
        for (auto& p : planes) p.reset(maxLevel, extent, maxDense);
        for (uint32_t x = 0, m = 1; x <= uint32_t(extent[0]); x += r, ++m) {
            Plane<CH>& cur = planes[m & 1];
            const Plane<CH>& prev = planes[(m - 1) & 1];
            cur.begin(m);
            for (size_t i = runStart[x]; i < runStart[x + 1]; ++i) {
                if (level[i] != maxLevel) continue;
                const Rel a(keys[i]);
                if (!parents) {
                    sink.one(i, zeroPred, zeroCtx);
                    continue;
                }
                const size_t s = cur.slot(a.y, a.z);
                const int64_t* q = prev.get(s);
                if (!q && a.y) q = cur.get(s - cur.dimZ());
                if (!q && a.z) q = cur.get(s - 1);
                src[0] = q;
                meanOf<CH>(src, q ? 1 : 0, pred, ctx);
                sink.one(i, pred, ctx);
                cur.put(s, &k[i * ch]);
            }
        }
    }

    // Each finer level: an anchor at an odd multiple of h on some axes sits in the middle of a
    // cell of edge 2h of the coarser levels, whose 2, 4 or 8 corners predict it.
    // levelRange visits the level-l anchors of x planes [x0, x1) (multiples of h) in order.
    auto levelRange = [&](int l, uint32_t x0, uint32_t x1, auto&& f) {
        const uint32_t h = uint32_t(1) << l, h2 = 2 * h;
        Plane<CH> planes[2];
        if (parents)
            for (auto& p : planes) p.reset(l + 1, extent, maxDense);
        uint32_t filled = x0 / h2; // planes of x = 2h m for m < filled are in place
        auto fill = [&](uint32_t m) { // plane number m + 1: the coarser anchors at x = 2h m
            Plane<CH>& p = planes[m & 1];
            p.begin(m + 1);
            const uint32_t x = m * h2;
            for (size_t i = runStart[x]; i < runStart[x + 1]; ++i) {
                if (level[i] <= l) continue;
                const Rel a(keys[i]);
                p.put(p.slot(a.y, a.z), &k[i * ch]);
            }
            filled = m + 1;
        };
        int64_t lpred[3];
        int lctx[3];
        const int64_t* lsrc[8];
        for (uint32_t x = x0; x < x1; x += h) {
            const uint32_t m = x / h2;
            const bool oddX = (x & h) != 0;
            if (parents)
                while (filled <= m + (oddX ? 1u : 0u)) fill(filled);
            const Plane<CH>& p0 = planes[m & 1];
            const Plane<CH>& p1 = planes[(m + 1) & 1];
            for (size_t i = runStart[x]; i < runStart[x + 1]; ++i) {
                if (level[i] != l) continue;
                if (!parents) {
                    f(i, zeroPred, zeroCtx);
                    continue;
                }
                const Rel a(keys[i]);
                const size_t s = p0.slot(a.y, a.z);
                const size_t dy = (a.y & h) ? p0.dimZ() : 0, dz = (a.z & h) ? 1 : 0;
                int count = 0;
                auto take = [&](const Plane<CH>& p, size_t at) {
                    if (const int64_t* v = p.get(at)) lsrc[count++] = v;
                };
                take(p0, s);
                if (dz) take(p0, s + dz);
                if (dy) {
                    take(p0, s + dy);
                    if (dz) take(p0, s + dy + dz);
                }
                if (oddX) {
                    take(p1, s);
                    if (dz) take(p1, s + dz);
                    if (dy) {
                        take(p1, s + dy);
                        if (dz) take(p1, s + dy + dz);
                    }
                }
                meanOf<CH>(lsrc, count, lpred, lctx);
                f(i, lpred, lctx);
            }
        }
    };
    for (int l = maxLevel - 1; l >= 0; --l) {
        const size_t count = perLevel[size_t(l) + 1];
        if (count == 0) continue;
        const uint32_t h = uint32_t(1) << l;
        const uint32_t positions = uint32_t(extent[0]) / h + 1; // x planes 0, h, .. extent
        const size_t nc = std::min<size_t>(sink.chunks(count), positions);
        if (nc <= 1) {
            levelRange(l, 0, positions * h, [&](size_t i, const int64_t* p, const int* c) { sink.one(i, p, c); });
            continue;
        }
        std::vector<ChunkPredictions<CH>> chunks(nc);
        util::forRange(nc, true, 1, [&](size_t b, size_t e) {
            for (size_t c = b; c < e; ++c) {
                auto& out = chunks[c];
                const size_t expect = count / nc + count / (4 * nc) + 16; // room for an uneven split
                out.idx.reserve(expect);
                out.pred.reserve(expect * ch);
                out.ctx.reserve(expect * ch);
                levelRange(l, uint32_t(c * positions / nc) * h, uint32_t((c + 1) * positions / nc) * h,
                           [&](size_t i, const int64_t* p, const int* cx) {
                               out.idx.push_back(uint32_t(i));
                               for (size_t q = 0; q < ch; ++q) {
                                   out.pred.push_back(p[q]);
                                   out.ctx.push_back(uint8_t(cx[q]));
                               }
                           });
            }
        });
        sink.many(chunks);
    }

    // The phantoms, each predicted by the real anchor at its position (an adjacent key). They
    // lie on the domain's faces, scattered through the anchor order: their keys and values are
    // fetched a few phantoms ahead.
    std::vector<uint32_t> phantoms;
    phantoms.reserve(perLevel[0]);
    for (size_t i = 0; i < n; ++i)
        if (level[i] < 0) phantoms.push_back(uint32_t(i));
    constexpr size_t kAhead = 8;
    for (size_t r = 0; r < phantoms.size(); ++r) {
        if (r + kAhead < phantoms.size()) {
            const size_t a = phantoms[r + kAhead];
            __builtin_prefetch(&keys[a - std::min<size_t>(a, 4)]);
            __builtin_prefetch(&k[(a - std::min<size_t>(a, 2)) * ch]);
        }
        const size_t i = phantoms[r];
        const uint64_t want = (keys[i] & ~uint64_t(31)) | lattice::TLattice::kRealAnchorCode;
        int count = 0;
        for (size_t j = i; j-- > 0 && (keys[j] >> 5) == (want >> 5);)
            if (keys[j] == want) src[count++] = &k[j * ch];
        for (size_t j = i + 1; count == 0 && j < n && (keys[j] >> 5) == (want >> 5); ++j)
            if (keys[j] == want) src[count++] = &k[j * ch];
        meanOf<CH>(src, count, pred, ctx);
        sink.one(i, pred, ctx);
    }
}

struct Cursor {
    const uint8_t* p;
    const uint8_t* end;
    const std::string& where;
    [[noreturn]] void fail(const std::string& what) const { throw FormatError(where + ": " + what); }
    uint8_t byte(const char* what)
    {
        if (p == end) fail(std::string("truncated ") + what);
        return *p++;
    }
    uint64_t varint(const char* what) { return detail::readVarintOrThrow(p, end, where, what); }
};

double entropyBits(const std::vector<uint8_t>& s)
{
    if (s.empty()) return 0.0;
    std::array<size_t, 256> h{};
    for (uint8_t b : s) ++h[b];
    double bits = 0.0;
    for (size_t c : h)
        if (c) bits -= double(c) * std::log2(double(c) / double(s.size()));
    return bits;
}

} // namespace

namespace {

struct Streams {
    std::vector<std::vector<uint8_t>> symbols; ///< per context, then the escapes last
    size_t escapes = 0;
};

/// The encoder's sink: each residual symbol appended to the stream of its context.
struct Encoder {
    const std::vector<int64_t>& k;
    size_t ch;
    bool contexts;
    bool threaded;
    Streams& st;
    size_t chunks(size_t count) const { return levelChunks(count, threaded); }
    void one(size_t i, const int64_t* pred, const int* ctx)
    {
        for (size_t c = 0; c < ch; ++c) put(k[i * ch + c] - pred[c], c, size_t(ctx[c]));
    }
    template <int CH> void many(const std::vector<ChunkPredictions<CH>>& chunks)
    {
        for (const auto& cp : chunks)
            for (size_t r = 0; r < cp.idx.size(); ++r)
                for (size_t c = 0; c < ch; ++c)
                    put(k[size_t(cp.idx[r]) * ch + c] - cp.pred[r * ch + c], c, cp.ctx[r * ch + c]);
    }
    void put(int64_t residual, size_t c, size_t ctx)
    {
        const uint64_t z = zigzag(residual);
        auto& s = st.symbols[contexts ? c * kContexts + ctx : 0];
        if (z < kEscape) {
            s.push_back(uint8_t(z));
        } else {
            s.push_back(kEscape);
            detail::appendVarint(st.symbols.back(), z - kEscape);
            ++st.escapes;
        }
    }
};

/// sweepChannels for @a channels (1 to 3).
template <typename Sink> void sweep(const KeyLayout& lat, Predictor predictor, int channels, const int64_t* k, Sink& sink)
{
    switch (channels) {
    case 1: sweepChannels<1>(lat, predictor, k, sink); break;
    case 2: sweepChannels<2>(lat, predictor, k, sink); break;
    default: sweepChannels<3>(lat, predictor, k, sink); break;
    }
}

/// The symbol streams of @a k under one configuration.
Streams makeStreams(const lattice::TLattice& lat, int channels, const std::vector<int64_t>& k, Predictor predictor,
                    bool contexts, bool threaded)
{
    Streams st;
    st.symbols.resize(contexts ? size_t(kContexts) * size_t(channels) + 1 : 2);
    // The sweep predicts from the values of the anchors visited before: all known here.
    Encoder enc{k, size_t(channels), contexts, threaded, st};
    sweep(KeyLayout(lat), predictor, channels, k.data(), enc);
    return st;
}

/// Each symbol stream of each of @a configs' streams compressed by zstd: every (configuration,
/// stream) pair is one task, so the configurations' large streams compress at the same time
/// (a configuration without contexts has one large stream). Each frame is made alone, so the
/// bytes do not depend on the thread count.
std::vector<std::vector<std::vector<uint8_t>>> compressStreams(const std::vector<Streams>& configs, int level,
                                                               bool threaded)
{
    std::vector<std::vector<std::vector<uint8_t>>> packed(configs.size());
    std::vector<std::pair<size_t, size_t>> tasks;
    for (size_t c = 0; c < configs.size(); ++c) {
        packed[c].resize(configs[c].symbols.size());
        for (size_t i = 0; i < configs[c].symbols.size(); ++i)
            if (!configs[c].symbols[i].empty()) tasks.push_back({c, i});
    }
    // Largest first, so that the longest compressions do not start last.
    std::stable_sort(tasks.begin(), tasks.end(), [&](const auto& a, const auto& b) {
        return configs[a.first].symbols[a.second].size() > configs[b.first].symbols[b.second].size();
    });
    util::forRange(tasks.size(), threaded, 1, [&](size_t b, size_t e) {
        for (size_t t = b; t < e; ++t) {
            const auto& s = configs[tasks[t].first].symbols[tasks[t].second];
            std::vector<uint8_t>& out = packed[tasks[t].first][tasks[t].second];
            out.resize(ZSTD_compressBound(s.size()));
            const size_t n = ZSTD_compress(out.data(), out.size(), s.data(), s.size(), level);
            if (ZSTD_isError(n)) throw ValueError(std::string("zstd: ") + ZSTD_getErrorName(n));
            out.resize(n);
        }
    });
    return packed;
}

/// The coded attribute: predictor, context flag, then per stream its symbol count and frame.
std::vector<uint8_t> packStreams(const Streams& st, const std::vector<std::vector<uint8_t>>& packed,
                                 Predictor predictor, bool contexts, double* entropy)
{
    std::vector<uint8_t> out;
    out.push_back(uint8_t(predictor));
    out.push_back(uint8_t(contexts ? 1 : 0));
    double bits = 0.0;
    for (size_t i = 0; i < st.symbols.size(); ++i) {
        bits += entropyBits(st.symbols[i]);
        detail::appendVarint(out, st.symbols[i].size());
        if (st.symbols[i].empty()) continue;
        detail::appendVarint(out, packed[i].size());
        out.insert(out.end(), packed[i].begin(), packed[i].end());
    }
    if (entropy) *entropy = bits;
    return out;
}

/// The decoder's sink: reads each anchor's symbols from the streams of their contexts. A
/// level in chunks is decoded in parallel: the chunks' predictions give each chunk's count of
/// symbols per stream, so their prefix sums place every chunk in every stream, and the escape
/// values (parsed once) are taken by index.
class Decoder {
public:
    Decoder(const std::vector<std::vector<uint8_t>>& streams, bool contexts, size_t ch, std::vector<int64_t>& k,
            const std::string& where, bool threaded)
        : mStreams(streams), mContexts(contexts), mCh(ch), mK(k), mWhere(where), mThreaded(threaded)
    {
        for (size_t s = 0; s < streams.size(); ++s) {
            mAt[s] = streams[s].data();
            mEnd[s] = mAt[s] + streams[s].size();
        }
        const uint8_t* p = streams.back().data();
        const uint8_t* end = p + streams.back().size();
        while (p != end) mEscapes.push_back(detail::readVarintOrThrow(p, end, where, "control value escape"));
    }
    Decoder(const Decoder&) = delete;

    size_t chunks(size_t count) const { return levelChunks(count, mThreaded); }

    void one(size_t i, const int64_t* pred, const int* ctx)
    {
        for (size_t c = 0; c < mCh; ++c) {
            const size_t s = stream(c, size_t(ctx[c]));
            if (mAt[s] == mEnd[s]) fail("control value stream ends early");
            mK[i * mCh + c] = value(pred[c], *mAt[s]++, mEscapeAt);
        }
    }

    template <int CH> void many(const std::vector<ChunkPredictions<CH>>& chunks)
    {
        const size_t nc = chunks.size(), ns = mStreams.size();
        // symbols per chunk and stream, then each chunk's first symbol in each stream
        std::vector<std::array<size_t, kMaxStreams>> first(nc);
        util::forRange(nc, true, 1, [&](size_t b, size_t e) {
            for (size_t c = b; c < e; ++c) {
                first[c].fill(0);
                const auto& cp = chunks[c];
                for (size_t r = 0; r < cp.idx.size(); ++r)
                    for (size_t q = 0; q < mCh; ++q) ++first[c][stream(q, cp.ctx[r * mCh + q])];
            }
        });
        for (size_t s = 0; s < ns; ++s) {
            size_t at = size_t(mAt[s] - mStreams[s].data());
            for (size_t c = 0; c < nc; ++c) {
                const size_t count = first[c][s];
                first[c][s] = at;
                at += count;
            }
            if (at > mStreams[s].size()) fail("control value stream ends early");
            mAt[s] = mStreams[s].data() + at;
        }
        // each chunk's first escape: the escapes among the symbols of the chunks before it
        std::vector<size_t> escape(nc + 1, 0);
        util::forRange(nc, true, 1, [&](size_t b, size_t e) {
            for (size_t c = b; c < e; ++c) {
                for (size_t s = 0; s < ns; ++s) {
                    const size_t to = c + 1 < nc ? first[c + 1][s] : size_t(mAt[s] - mStreams[s].data());
                    escape[c + 1] += size_t(std::count(mStreams[s].data() + first[c][s], mStreams[s].data() + to, kEscape));
                }
            }
        });
        escape[0] = mEscapeAt;
        for (size_t c = 0; c < nc; ++c) escape[c + 1] += escape[c];
        if (escape[nc] > mEscapes.size()) fail("control value escapes end early");
        util::forRange(nc, true, 1, [&](size_t b, size_t e) {
            for (size_t c = b; c < e; ++c) {
                const auto& cp = chunks[c];
                const uint8_t* at[kMaxStreams];
                for (size_t s = 0; s < ns; ++s) at[s] = mStreams[s].data() + first[c][s];
                size_t esc = escape[c];
                for (size_t r = 0; r < cp.idx.size(); ++r)
                    for (size_t q = 0; q < mCh; ++q)
                        mK[size_t(cp.idx[r]) * mCh + q] =
                            value(cp.pred[r * mCh + q], *at[stream(q, cp.ctx[r * mCh + q])]++, esc);
            }
        });
        mEscapeAt = escape[nc];
    }

private:
    static constexpr size_t kMaxStreams = size_t(kContexts) * 3 + 1;
    [[noreturn]] void fail(const std::string& what) const { throw FormatError(mWhere + ": " + what); }
    size_t stream(size_t c, size_t ctx) const { return mContexts ? c * kContexts + ctx : 0; }
    /// The value of symbol @a z after prediction @a pred, taking escape @a esc if it is one.
    int64_t value(int64_t pred, uint64_t z, size_t& esc) const
    {
        if (z == kEscape) {
            if (esc >= mEscapes.size()) fail("control value escapes end early");
            const uint64_t extra = mEscapes[esc++];
            if (extra > (uint64_t(1) << 60)) fail("control value escape out of range");
            z = kEscape + extra;
        }
        // |pred| <= kMaxMagnitude, |residual| <= 2^59: no overflow
        const int64_t v = pred + unzigzag(z);
        if (v > kMaxMagnitude || v < -kMaxMagnitude) fail("decoded control value out of range");
        return v;
    }

    const std::vector<std::vector<uint8_t>>& mStreams;
    bool mContexts;
    size_t mCh;
    std::vector<int64_t>& mK;
    const std::string& mWhere;
    bool mThreaded;
    const uint8_t* mAt[kMaxStreams];
    const uint8_t* mEnd[kMaxStreams];
    std::vector<uint64_t> mEscapes;
    size_t mEscapeAt = 0;
};

} // namespace

std::vector<uint8_t> encodeQuantised(const lattice::TLattice& lat, int channels, const std::vector<int64_t>& k,
                                     const CodingOptions& options, CodingReport* report)
{
    if (channels < 1 || channels > 3 || k.size() != lat.anchorCount() * size_t(channels))
        throw ValueError("control value count does not match the lattice");
    for (int64_t v : k)
        if (v > kMaxMagnitude || v < -kMaxMagnitude) throw ValueError("quantised control value out of range");
    struct Config {
        Predictor predictor;
        bool contexts;
    };
    const std::vector<Config> configs =
        options.search ? std::vector<Config>{{Predictor::Parents, true}, {Predictor::Parents, false}, {Predictor::None, false}}
                       : std::vector<Config>{{options.predictor, options.contexts}};
    // Every configuration's streams first (cheap), then all their frames at once.
    std::vector<Streams> streams(configs.size());
    for (size_t c = 0; c < configs.size(); ++c)
        streams[c] = makeStreams(lat, channels, k, configs[c].predictor, configs[c].contexts, options.threaded);
    const auto packed = compressStreams(streams, options.zstdLevel, options.threaded);
    std::vector<uint8_t> best;
    for (size_t c = 0; c < configs.size(); ++c) {
        const Config& cf = configs[c];
        double bits = 0.0;
        std::vector<uint8_t> out = packStreams(streams[c], packed[c], cf.predictor, cf.contexts, &bits);
        if (best.empty() || out.size() < best.size()) {
            best = std::move(out);
            if (report) {
                report->bytes = best.size();
                report->entropyBits = bits;
                report->escapes = streams[c].escapes;
                report->predictor = cf.predictor;
                report->contexts = cf.contexts;
            }
        }
    }
    return best;
}

std::vector<int64_t> decodeQuantised(const lattice::TLattice& lat, int channels, const uint8_t* data, size_t size,
                                     const std::string& where, bool threaded)
{
    return decodeQuantised(lat.anchorKeys(), lat.domain(), lat.rootSize(), channels, data, size, where, threaded);
}

std::vector<int64_t> decodeQuantised(const std::vector<uint64_t>& keys, const lattice::IntBox& domain, int32_t rootSize,
                                     int channels, const uint8_t* data, size_t size, const std::string& where,
                                     bool threaded)
{
    const KeyLayout lat{&keys, domain, rootSize};
    Cursor in{data, data + size, where};
    if (channels < 1 || channels > 3) in.fail("bad channel count");
    const uint8_t pr = in.byte("control value coding");
    if (pr > uint8_t(Predictor::Parents)) in.fail("unknown control value predictor " + std::to_string(pr));
    const uint8_t flags = in.byte("control value coding");
    if (flags > 1) in.fail("unknown control value coding flags");
    const bool contexts = flags & 1;
    const size_t ch = size_t(channels);
    const size_t nvalues = keys.size() * ch;
    std::vector<std::vector<uint8_t>> streams(contexts ? size_t(kContexts) * ch + 1 : 2);
    struct Frame {
        const uint8_t* p;
        size_t n;
    };
    std::vector<Frame> frames(streams.size(), Frame{nullptr, 0});
    size_t total = 0;
    for (size_t s = 0; s < streams.size(); ++s) {
        const uint64_t raw = in.varint("control value stream");
        const bool escape = s + 1 == streams.size();
        // symbols: one byte per value in all; escapes: at most ten bytes per value
        if (raw > (escape ? 10 * uint64_t(nvalues) : uint64_t(nvalues - total)))
            in.fail("control value stream of " + std::to_string(raw) + " bytes exceeds the lattice's values");
        if (!escape) total += size_t(raw);
        if (raw == 0) continue;
        const uint64_t n = in.varint("control value stream");
        if (n > uint64_t(in.end - in.p)) in.fail("truncated control value stream");
        streams[s].resize(size_t(raw));
        frames[s] = {in.p, size_t(n)};
        in.p += n;
    }
    if (total != nvalues)
        in.fail("control value streams hold " + std::to_string(total) + " values, the lattice has " +
                std::to_string(nvalues));
    if (in.p != in.end) in.fail("trailing bytes after the control values");
    std::vector<uint8_t> bad(streams.size(), 0);
    util::forRange(streams.size(), threaded, 1, [&](size_t b, size_t e) {
        for (size_t s = b; s < e; ++s) {
            if (streams[s].empty()) continue;
            const size_t got = ZSTD_decompress(streams[s].data(), streams[s].size(), frames[s].p, frames[s].n);
            bad[s] = ZSTD_isError(got) || got != streams[s].size();
        }
    });
    for (uint8_t b : bad)
        if (b) in.fail("corrupt control value stream");

    std::vector<int64_t> k(nvalues, 0);
    Decoder dec(streams, contexts, ch, k, where, threaded);
    sweep(lat, Predictor(pr), channels, k.data(), dec);
    return k;
}

} // namespace io
} // namespace tsvdb
