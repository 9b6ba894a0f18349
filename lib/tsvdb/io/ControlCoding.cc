// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/ControlCoding.h>

#include <tsvdb/Exception.h>
#include <tsvdb/io/Varint.h>
#include <tsvdb/util/Parallel.h>

#include <zstd.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <memory>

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

/// Search positions for TLattice::findAnchorNear, one per offset {-1,0,1}^3 (index 13: the
/// anchor's own position): the same offset from anchors taken in index order lands on keys in
/// increasing order, so each search starts next to the previous one.
struct Cursors {
    size_t at[27];
    explicit Cursors(size_t start) { std::fill(at, at + 27, start); }
};

/// The coarse-to-fine order of the anchors (by level, coarsest first, then by index) and the
/// prediction of each from those before it.
class Plan {
public:
    Plan(const lattice::TLattice& lat, Predictor predictor, bool threaded) : mLat(lat), mPredictor(predictor)
    {
        const auto& anchors = lat.anchors();
        const size_t n = anchors.size();
        while ((1 << (mMaxLevel + 1)) <= lat.rootSize()) ++mMaxLevel;
        mLevel.resize(n);
        mPosition.resize(n);
        util::forRange(n, threaded, size_t(1) << 14, [&](size_t b, size_t e) {
            for (size_t i = b; i < e; ++i) {
                mPosition[i] = anchors[i].position;
                int l = mMaxLevel;
                for (int a = 0; a < 3; ++a) {
                    const uint32_t c = uint32_t(anchors[i].position[a] - lat.origin()[a]);
                    if (c) l = std::min(l, __builtin_ctz(c));
                }
                mLevel[i] = int8_t(anchors[i].isPhantom() ? -1 : l);
            }
        });
        // groups: real levels mMaxLevel .. 0, then the phantoms
        const size_t groups = size_t(mMaxLevel) + 2;
        std::vector<size_t> count(groups, 0);
        for (size_t i = 0; i < n; ++i) ++count[group(i)];
        mGroupStart.assign(groups + 1, 0);
        for (size_t g = 0; g < groups; ++g) mGroupStart[g + 1] = mGroupStart[g] + count[g];
        std::vector<size_t> at(mGroupStart.begin(), mGroupStart.end() - 1);
        mOrder.resize(n);
        for (size_t i = 0; i < n; ++i) mOrder[at[group(i)]++] = uint32_t(i);
    }

    const std::vector<uint32_t>& order() const { return mOrder; }
    /// Order positions [first, second) of group @a g: 0 = the root corners, which depend on
    /// each other (predicted serially); every later group depends only on earlier groups.
    size_t groupCount() const { return mGroupStart.size() - 1; }
    std::pair<size_t, size_t> groupRange(size_t g) const { return {mGroupStart[g], mGroupStart[g + 1]}; }

    /// Prediction of anchor @a i per channel from the values @a k of anchors in earlier groups
    /// (or, for root corners, earlier root corners), and the context class of each channel.
    void predict(size_t i, const int64_t* k, int channels, int64_t* pred, int* ctx, Cursors& cur) const
    {
        const lattice::Coord& position = mPosition[i];
        int64_t sum[3] = {0, 0, 0}, lo[3], hi[3];
        int64_t count = 0;
        for (int c = 0; c < channels; ++c) {
            lo[c] = INT64_MAX;
            hi[c] = INT64_MIN;
        }
        auto use = [&](int64_t j) {
            if (j < 0) return;
            ++count;
            for (int c = 0; c < channels; ++c) {
                const int64_t v = k[size_t(j) * size_t(channels) + size_t(c)];
                sum[c] += v;
                lo[c] = std::min(lo[c], v);
                hi[c] = std::max(hi[c], v);
            }
        };
        auto find = [&](const lattice::Coord& q, int offset) { return mLat.findAnchorNear(q, cur.at[offset]); };
        if (mLevel[i] < 0) { // a phantom
            use(find(position, 13));
        } else if (mPredictor == Predictor::Parents) {
            const int32_t h = int32_t(1) << mLevel[i];
            if (mLevel[i] == mMaxLevel) { // a root corner: the previous one along x, else y, else z
                static const int kBack[3] = {12, 10, 4}; // offset index of -h along x, y, z
                for (int a = 0; a < 3 && count == 0; ++a) {
                    lattice::Coord q = position;
                    q[a] -= h;
                    use(find(q, kBack[a]));
                }
            } else {
                int odd[3], nodd = 0; // axes where the anchor sits at an odd multiple of h
                for (int a = 0; a < 3; ++a)
                    if (((position[a] - mLat.origin()[a]) >> mLevel[i]) & 1) odd[nodd++] = a;
                for (int corner = 0; corner < (1 << nodd); ++corner) {
                    lattice::Coord q = position;
                    int offset = 13; // (dx + 1) + 3 (dy + 1) + 9 (dz + 1)
                    static const int kStride[3] = {1, 3, 9};
                    for (int b = 0; b < nodd; ++b) {
                        const bool up = (corner >> b) & 1;
                        q[odd[b]] += up ? h : -h;
                        offset += up ? kStride[odd[b]] : -kStride[odd[b]];
                    }
                    use(find(q, offset));
                }
            }
        }
        for (int c = 0; c < channels; ++c) {
            if (count == 0) {
                pred[c] = 0;
                ctx[c] = 0;
                continue;
            }
            pred[c] = floorDiv(2 * sum[c] + count, 2 * count);
            ctx[c] = std::min(kContexts - 1, bitLength(uint64_t(hi[c] - lo[c])));
        }
    }

private:
    size_t group(size_t i) const { return mLevel[i] < 0 ? size_t(mMaxLevel) + 1 : size_t(mMaxLevel - mLevel[i]); }

    const lattice::TLattice& mLat;
    Predictor mPredictor;
    int mMaxLevel = 0;
    std::vector<int8_t> mLevel; ///< per anchor; -1 for phantoms
    /// Per anchor, copied out of the 76-byte anchors once: predict() reads 12 bytes per anchor.
    std::vector<lattice::Coord> mPosition;
    std::vector<uint32_t> mOrder;
    std::vector<size_t> mGroupStart;
};

/// Predictions and contexts of order positions [b, e) (in parallel unless they depend on each
/// other, as the root corners do: then @a serial).
struct Predictions {
    std::vector<int64_t> pred;
    std::vector<int> ctx;
    void compute(const Plan& plan, size_t b, size_t e, const int64_t* k, int channels, bool threaded)
    {
        const size_t ch = size_t(channels);
        pred.resize((e - b) * ch);
        ctx.resize((e - b) * ch);
        util::forRange(e - b, threaded, 4096, [&](size_t lo, size_t hi) {
            Cursors cur(plan.order()[b + lo]);
            for (size_t r = lo; r < hi; ++r)
                plan.predict(plan.order()[b + r], k, channels, &pred[r * ch], &ctx[r * ch], cur);
        });
    }
};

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

/// The symbol streams of @a k under one configuration.
Streams makeStreams(const lattice::TLattice& lat, int channels, const std::vector<int64_t>& k, Predictor predictor,
                    bool contexts, bool threaded)
{
    const Plan plan(lat, predictor, threaded);
    const size_t ch = size_t(channels);
    Streams st;
    st.symbols.resize(contexts ? size_t(kContexts) * ch + 1 : 2);
    std::vector<uint8_t>& esc = st.symbols.back();
    Predictions p;
    for (size_t g = 0; g < plan.groupCount(); ++g) {
        const auto [b, e] = plan.groupRange(g);
        // Every group's predictions read only values of earlier groups (or, within the root
        // corners, earlier root corners): all known to the encoder, so any order works here.
        p.compute(plan, b, e, k.data(), channels, threaded);
        for (size_t r = 0; r < e - b; ++r) {
            const size_t i = plan.order()[b + r];
            for (size_t c = 0; c < ch; ++c) {
                const uint64_t z = zigzag(k[i * ch + c] - p.pred[r * ch + c]);
                auto& s = st.symbols[contexts ? c * kContexts + size_t(p.ctx[r * ch + c]) : 0];
                if (z < kEscape) {
                    s.push_back(uint8_t(z));
                } else {
                    s.push_back(kEscape);
                    detail::appendVarint(esc, z - kEscape);
                    ++st.escapes;
                }
            }
        }
    }
    return st;
}

std::vector<uint8_t> packStreams(const Streams& st, Predictor predictor, bool contexts, int level, bool threaded,
                                 double* entropy)
{
    std::vector<std::vector<uint8_t>> packed(st.symbols.size());
    util::forRange(st.symbols.size(), threaded, 1, [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i) {
            const auto& s = st.symbols[i];
            if (s.empty()) continue;
            packed[i].resize(ZSTD_compressBound(s.size()));
            const size_t n = ZSTD_compress(packed[i].data(), packed[i].size(), s.data(), s.size(), level);
            if (ZSTD_isError(n)) throw ValueError(std::string("zstd: ") + ZSTD_getErrorName(n));
            packed[i].resize(n);
        }
    });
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
    std::vector<uint8_t> best;
    for (const Config& cf : configs) {
        const Streams st = makeStreams(lat, channels, k, cf.predictor, cf.contexts, options.threaded);
        double bits = 0.0;
        std::vector<uint8_t> out = packStreams(st, cf.predictor, cf.contexts, options.zstdLevel, options.threaded, &bits);
        if (best.empty() || out.size() < best.size()) {
            best = std::move(out);
            if (report) {
                report->bytes = best.size();
                report->entropyBits = bits;
                report->escapes = st.escapes;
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
    Cursor in{data, data + size, where};
    if (channels < 1 || channels > 3) in.fail("bad channel count");
    const uint8_t pr = in.byte("control value coding");
    if (pr > uint8_t(Predictor::Parents)) in.fail("unknown control value predictor " + std::to_string(pr));
    const uint8_t flags = in.byte("control value coding");
    if (flags > 1) in.fail("unknown control value coding flags");
    const bool contexts = flags & 1;
    const size_t ch = size_t(channels);
    const size_t nvalues = lat.anchorCount() * ch;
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

    const Plan plan(lat, Predictor(pr), threaded);
    std::vector<int64_t> k(nvalues, 0);
    std::vector<size_t> at(streams.size(), 0);
    Cursor esc{streams.back().data(), streams.back().data() + streams.back().size(), where};
    auto next = [&](size_t s) -> int64_t {
        if (at[s] >= streams[s].size()) in.fail("control value stream ends early");
        uint64_t z = streams[s][at[s]++];
        if (z == kEscape) {
            const uint64_t extra = esc.varint("control value escape");
            if (extra > (uint64_t(1) << 60)) in.fail("control value escape out of range");
            z = kEscape + extra;
        }
        return unzigzag(z);
    };
    auto store = [&](size_t i, size_t c, int64_t pred, int64_t r) {
        const int64_t v = pred + r; // |pred| <= kMaxMagnitude, |r| <= 2^59: no overflow
        if (v > kMaxMagnitude || v < -kMaxMagnitude) in.fail("decoded control value out of range");
        k[i * ch + c] = v;
    };
    Predictions p;
    for (size_t g = 0; g < plan.groupCount(); ++g) {
        const auto [b, e] = plan.groupRange(g);
        if (g == 0) { // root corners depend on earlier root corners: one at a time
            int64_t pred[3];
            int ctx[3];
            Cursors cur(0);
            for (size_t r = b; r < e; ++r) {
                const size_t i = plan.order()[r];
                plan.predict(i, k.data(), channels, pred, ctx, cur);
                for (size_t c = 0; c < ch; ++c) store(i, c, pred[c], next(contexts ? c * kContexts + size_t(ctx[c]) : 0));
            }
            continue;
        }
        p.compute(plan, b, e, k.data(), channels, threaded);
        for (size_t r = 0; r < e - b; ++r) {
            const size_t i = plan.order()[b + r];
            for (size_t c = 0; c < ch; ++c)
                store(i, c, p.pred[r * ch + c], next(contexts ? c * kContexts + size_t(p.ctx[r * ch + c]) : 0));
        }
    }
    return k;
}

} // namespace io
} // namespace tsvdb
