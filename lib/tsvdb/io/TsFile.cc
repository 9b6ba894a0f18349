// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/TsFile.h>

#include <tsvdb/Exception.h>
#include <tsvdb/io/ControlCoding.h>
#include <tsvdb/io/Varint.h>
#include <tsvdb/util/Parallel.h>

#include <zlib.h>
#include <zstd.h>

#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>

namespace tsvdb {
namespace io {

namespace {

const uint8_t kMagic[8] = {0x89, 'T', 'S', 'V', 'D', 'B', '\r', '\n'};
constexpr size_t kMaxName = 4096;

// ---------------------------------------------------------------------------------------
// Little-endian byte writer / bounds-checked reader.

class Writer {
public:
    std::vector<uint8_t> buf;
    void bytes(const void* p, size_t n)
    {
        const uint8_t* b = static_cast<const uint8_t*>(p);
        buf.insert(buf.end(), b, b + n);
    }
    template <typename T> void le(T v)
    {
        static_assert(std::is_integral<T>::value, "integers only");
        using U = typename std::make_unsigned<T>::type;
        U u = U(v);
        for (size_t i = 0; i < sizeof(T); ++i) buf.push_back(uint8_t(u >> (8 * i)));
    }
    void u8(uint8_t v) { buf.push_back(v); }
    void u32(uint32_t v) { le(v); }
    void i32(int32_t v) { le(v); }
    void u64(uint64_t v) { le(v); }
    void f64(double v)
    {
        uint64_t u;
        std::memcpy(&u, &v, 8);
        le(u);
    }
    void f32(float v)
    {
        uint32_t u;
        std::memcpy(&u, &v, 4);
        le(u);
    }
    void str(const std::string& s)
    {
        u32(uint32_t(s.size()));
        bytes(s.data(), s.size());
    }
    void varint(uint64_t v) { detail::appendVarint(buf, v); }
    void zigzag(int64_t v) { varint(detail::zigzag(v)); }
};

class Reader {
public:
    Reader(const uint8_t* p, size_t n, const std::string& where) : mP(p), mEnd(p + n), mWhere(where) {}
    size_t remaining() const { return size_t(mEnd - mP); }
    [[noreturn]] void fail(const std::string& what) const { throw FormatError(mWhere + ": " + what); }
    void need(size_t n, const char* what) const
    {
        if (remaining() < n) fail(std::string("truncated ") + what);
    }
    template <typename T> T le(const char* what)
    {
        need(sizeof(T), what);
        using U = typename std::make_unsigned<T>::type;
        U u = 0;
        for (size_t i = 0; i < sizeof(T); ++i) u = U(u | (U(mP[i]) << (8 * i)));
        mP += sizeof(T);
        return T(u);
    }
    uint8_t u8(const char* w) { return le<uint8_t>(w); }
    uint32_t u32(const char* w) { return le<uint32_t>(w); }
    int32_t i32(const char* w) { return le<int32_t>(w); }
    uint64_t u64(const char* w) { return le<uint64_t>(w); }
    double f64(const char* w)
    {
        const uint64_t u = le<uint64_t>(w);
        double v;
        std::memcpy(&v, &u, 8);
        return v;
    }
    float f32(const char* w)
    {
        const uint32_t u = le<uint32_t>(w);
        float v;
        std::memcpy(&v, &u, 4);
        return v;
    }
    double finite(const char* w)
    {
        const double v = f64(w);
        if (!std::isfinite(v)) fail(std::string("non-finite ") + w);
        return v;
    }
    std::string str(const char* what, size_t maxLen = kMaxName)
    {
        const uint32_t n = u32(what);
        if (n > maxLen) fail(std::string(what) + " is " + std::to_string(n) + " bytes long");
        need(n, what);
        std::string s(reinterpret_cast<const char*>(mP), n);
        mP += n;
        return s;
    }
    uint64_t varint(const char* what) { return detail::readVarintOrThrow(mP, mEnd, mWhere, what); }
    int64_t zigzag(const char* what) { return detail::unzigzag(varint(what)); }
    const std::string& where() const { return mWhere; }
    const uint8_t* take(size_t n, const char* what)
    {
        need(n, what);
        const uint8_t* p = mP;
        mP += n;
        return p;
    }

private:
    const uint8_t* mP;
    const uint8_t* mEnd;
    std::string mWhere;
};


// ---------------------------------------------------------------------------------------
// Version 2 helpers: zstd frames, byte planes, split bits by depth.

std::vector<uint8_t> zstdCompress(const std::vector<uint8_t>& raw, int level)
{
    std::vector<uint8_t> z(ZSTD_compressBound(raw.size()));
    const size_t n = ZSTD_compress(z.data(), z.size(), raw.data(), raw.size(), level);
    if (ZSTD_isError(n)) throw ValueError(std::string("zstd: ") + ZSTD_getErrorName(n));
    z.resize(n);
    return z;
}

/// A zstd frame: raw size (varint), frame size (varint), frame; an empty payload has no frame.
void putFrame(Writer& w, const std::vector<uint8_t>& raw, int level)
{
    w.varint(raw.size());
    if (raw.empty()) return;
    const std::vector<uint8_t> z = zstdCompress(raw, level);
    w.varint(z.size());
    w.bytes(z.data(), z.size());
}

/// Reads putFrame's output; the raw size must be at most @a maxRaw (checked before allocating).
std::vector<uint8_t> getFrame(Reader& r, uint64_t maxRaw, const char* what)
{
    const uint64_t raw = r.varint(what);
    if (raw > maxRaw) r.fail(std::string(what) + " of " + std::to_string(raw) + " bytes exceeds what the lattice needs");
    std::vector<uint8_t> out;
    if (raw == 0) return out;
    const uint64_t n = r.varint(what);
    if (n > r.remaining()) r.fail(std::string("truncated ") + what);
    // zstd expands at most 32768-fold (a run-length block): refuse a larger claim before allocating
    if (raw / 32768 > n) r.fail(std::string("corrupt ") + what + ": its size does not match its frame");
    const uint8_t* p = r.take(size_t(n), what);
    out.resize(size_t(raw));
    const size_t got = ZSTD_decompress(out.data(), out.size(), p, size_t(n));
    if (ZSTD_isError(got) || got != raw) r.fail(std::string("corrupt ") + what);
    return out;
}

/// Little-endian values as byte planes (all first bytes, then all second bytes, ...): the
/// exponent and high mantissa bytes of nearby values repeat, which zstd then finds.
template <typename T> std::vector<uint8_t> toPlanes(const std::vector<T>& v)
{
    std::vector<uint8_t> out(v.size() * sizeof(T));
    for (size_t i = 0; i < v.size(); ++i) {
        uint8_t b[sizeof(T)];
        std::memcpy(b, &v[i], sizeof(T));
        for (size_t k = 0; k < sizeof(T); ++k) out[k * v.size() + i] = b[k];
    }
    return out;
}
template <typename T> std::vector<T> fromPlanes(const std::vector<uint8_t>& planes, size_t n)
{
    std::vector<T> v(n);
    for (size_t i = 0; i < n; ++i) {
        uint8_t b[sizeof(T)];
        for (size_t k = 0; k < sizeof(T); ++k) b[k] = planes[k * n + i];
        std::memcpy(&v[i], b, sizeof(T));
    }
    return v;
}

constexpr int kMaxDepth = 13; // roots are at most 4096 voxels: depths 0..12

/// The pre-order split bits of every root, regrouped by depth (each depth's bits in pre-order):
/// deep levels are mostly leaves, shallow ones mostly split, so each depth compresses alone.
std::vector<std::vector<bool>> bitsByDepth(const std::vector<bool>& preorder, int32_t roots)
{
    std::vector<std::vector<bool>> out;
    size_t pos = 0;
    std::vector<int> stack; // depths of the nodes still to visit
    for (int32_t r = 0; r < roots; ++r) {
        stack.push_back(0);
        while (!stack.empty()) {
            const int d = stack.back();
            stack.pop_back();
            if (pos >= preorder.size() || d >= kMaxDepth) throw ValueError("inconsistent lattice structure bits");
            if (out.size() <= size_t(d)) out.resize(size_t(d) + 1);
            const bool split = preorder[pos++];
            out[size_t(d)].push_back(split);
            if (split)
                for (int c = 0; c < 8; ++c) stack.push_back(d + 1);
        }
    }
    return out;
}

/// The inverse of bitsByDepth. @throw ValueError if the counts do not describe whole octrees.
std::vector<bool> preorderFromDepths(const std::vector<std::vector<bool>>& depths, int32_t roots)
{
    std::vector<bool> out;
    std::vector<size_t> at(depths.size(), 0);
    std::vector<int> stack;
    for (int32_t r = 0; r < roots; ++r) {
        stack.push_back(0);
        while (!stack.empty()) {
            const int d = stack.back();
            stack.pop_back();
            if (size_t(d) >= depths.size() || at[size_t(d)] >= depths[size_t(d)].size())
                throw ValueError("lattice structure bits end early at depth " + std::to_string(d));
            const bool split = depths[size_t(d)][at[size_t(d)]++];
            out.push_back(split);
            if (split)
                for (int c = 0; c < 8; ++c) stack.push_back(d + 1);
        }
    }
    for (size_t d = 0; d < depths.size(); ++d)
        if (at[d] != depths[d].size()) throw ValueError("lattice structure has unused bits at depth " + std::to_string(d));
    return out;
}

std::vector<uint8_t> packBits(const std::vector<bool>& bits)
{
    std::vector<uint8_t> packed((bits.size() + 7) / 8, 0);
    for (size_t i = 0; i < bits.size(); ++i)
        if (bits[i]) packed[i >> 3] = uint8_t(packed[i >> 3] | (1u << (i & 7)));
    return packed;
}

uint32_t sectionCrc(const char tag[4], uint64_t len, const uint8_t* payload)
{
    uint8_t head[12];
    std::memcpy(head, tag, 4);
    for (int i = 0; i < 8; ++i) head[4 + i] = uint8_t(len >> (8 * i));
    uLong crc = crc32(0L, Z_NULL, 0);
    crc = crc32(crc, head, 12);
    // zlib takes uInt lengths: feed large payloads in chunks.
    size_t off = 0;
    while (off < len) {
        const size_t n = std::min<size_t>(size_t(len - off), size_t(1) << 30);
        crc = crc32(crc, payload + off, uInt(n));
        off += n;
    }
    return uint32_t(crc);
}

void section(Writer& out, const char tag[4], const Writer& payload)
{
    out.bytes(tag, 4);
    out.u64(payload.buf.size());
    out.bytes(payload.buf.data(), payload.buf.size());
    out.u32(sectionCrc(tag, payload.buf.size(), payload.buf.data()));
}

void writeStats(Writer& w, const model::FitStats& s)
{
    w.u8(s.valid ? 1 : 0);
    w.u64(s.sampleCount);
    w.f64(s.valueMin);
    w.f64(s.valueMax);
    w.u64(s.controlPoints);
    w.f64(s.maxError);
    w.f64(s.meanError);
    w.f64(s.rmse);
    w.f64(s.tolerance);
    w.u8(s.toleranceReached ? 1 : 0);
    w.f64(s.smoothing);
    w.f64(s.seconds);
    w.u32(uint32_t(s.iterations.size()));
    for (const auto& it : s.iterations) {
        w.u64(it.controlPoints);
        w.f64(it.maxError);
        w.f64(it.meanError);
        w.f64(it.seconds);
    }
}

model::FitStats readStats(Reader& r)
{
    model::FitStats s;
    s.valid = r.u8("fit statistics") != 0;
    s.sampleCount = r.u64("fit statistics");
    s.valueMin = r.finite("fit value range");
    s.valueMax = r.finite("fit value range");
    s.controlPoints = r.u64("fit statistics");
    s.maxError = r.finite("fit max error");
    s.meanError = r.finite("fit mean error");
    s.rmse = r.finite("fit RMSE");
    s.tolerance = r.finite("fit tolerance");
    s.toleranceReached = r.u8("fit statistics") != 0;
    s.smoothing = r.finite("fit smoothing");
    s.seconds = r.finite("fit seconds");
    const uint32_t n = r.u32("fit iteration count");
    if (uint64_t(n) * 32 > r.remaining()) r.fail("fit iteration count " + std::to_string(n) + " exceeds the section");
    s.iterations.resize(n);
    for (auto& it : s.iterations) {
        it.controlPoints = r.u64("fit iteration");
        it.maxError = r.finite("fit iteration");
        it.meanError = r.finite("fit iteration");
        it.seconds = r.finite("fit iteration");
    }
    return s;
}

void writeAttributeV1(Writer& w, const model::Attribute& a)
{
    w.str(a.name());
    w.u8(uint8_t(a.type()));
    w.u8(uint8_t(a.precision()));
    for (double b : a.background()) w.f64(b);
    const std::vector<bool> bits = a.lattice().structureBits();
    w.u64(bits.size());
    const std::vector<uint8_t> packed = packBits(bits);
    w.bytes(packed.data(), packed.size());
    w.u64(a.lattice().anchorCount());
    for (double v : a.controlValues()) {
        if (a.precision() == model::Precision::Float32) w.f32(float(v));
        else w.f64(v);
    }
    writeStats(w, a.fitStats());
}

void writeAttributeV2(Writer& w, const model::Attribute& a, const WriteOptions& o)
{
    const bool quantised = a.quantisationStep() > 0.0;
    w.str(a.name());
    w.u8(uint8_t(a.type()));
    w.u8(uint8_t(a.precision()));
    w.u8(quantised ? 1 : 0);
    for (double b : a.background()) w.f64(b);
    const std::vector<std::vector<bool>> depths = bitsByDepth(a.lattice().structureBits(), a.lattice().rootCount());
    w.u8(uint8_t(depths.size()));
    for (const auto& d : depths) {
        w.varint(d.size());
        putFrame(w, packBits(d), o.zstdLevel);
    }
    w.u64(a.lattice().anchorCount());
    if (quantised) {
        w.f64(a.quantisationStep());
        CodingOptions co;
        co.zstdLevel = o.zstdLevel;
        co.threaded = o.threaded;
        const std::vector<uint8_t> blob = encodeQuantised(a.lattice(), a.channels(), a.quantisedValues(), co);
        w.varint(blob.size());
        w.bytes(blob.data(), blob.size());
    } else if (a.precision() == model::Precision::Float32) {
        std::vector<float> v(a.controlValues().begin(), a.controlValues().end());
        putFrame(w, toPlanes(v), o.zstdLevel);
    } else {
        putFrame(w, toPlanes(a.controlValues()), o.zstdLevel);
    }
    writeStats(w, a.fitStats());
}

model::Attribute readAttribute(Reader& r, const model::TSplineVolume& m, uint32_t version, const ReadOptions& options,
                               FileLayout::Attribute* layout)
{
    const model::Extraction extraction = options.extraction;
    const bool evaluationOnly = options.evaluationOnly && extraction == model::Extraction::Bricks;
    std::string name = r.str("attribute name");
    if (name.empty()) r.fail("empty attribute name");
    const uint8_t type = r.u8("attribute type");
    if (type > 1) r.fail("attribute '" + name + "' has unknown type " + std::to_string(type));
    const uint8_t prec = r.u8("attribute precision");
    if (prec > 1) r.fail("attribute '" + name + "' has unknown precision " + std::to_string(prec));
    const uint8_t coding = version >= 2 ? r.u8("attribute coding") : 0;
    if (coding > 1) r.fail("attribute '" + name + "' has unknown control value coding " + std::to_string(coding));
    const auto atype = model::AttributeType(type);
    const int nc = model::channelCount(atype);
    std::vector<double> bg(static_cast<size_t>(nc));
    for (double& b : bg) b = r.finite("attribute background");

    lattice::TLattice lat = m.makeLattice();
    const size_t structureStart = r.remaining();
    std::vector<bool> bits;
    if (version >= 2) {
        const uint8_t ndepth = r.u8("lattice structure");
        if (ndepth == 0 || ndepth > kMaxDepth) r.fail("attribute '" + name + "': lattice structure of " +
                                                      std::to_string(ndepth) + " levels");
        std::vector<std::vector<bool>> depths(ndepth);
        uint64_t most = uint64_t(lat.rootCount()); // nodes a depth can have: 8 per split above
        for (auto& d : depths) {
            const uint64_t n = r.varint("lattice structure");
            if (n > most) r.fail("attribute '" + name + "': lattice structure bits do not form octrees");
            const std::vector<uint8_t> packed = getFrame(r, (n + 7) / 8, "lattice structure");
            if (packed.size() != (n + 7) / 8) r.fail("attribute '" + name + "': lattice structure frame has the wrong size");
            d.resize(size_t(n));
            uint64_t splits = 0;
            for (size_t i = 0; i < d.size(); ++i) splits += (d[i] = (packed[i >> 3] >> (i & 7)) & 1);
            most = 8 * splits;
        }
        try {
            bits = preorderFromDepths(depths, lat.rootCount());
        } catch (const ValueError& e) {
            r.fail("attribute '" + name + "': " + e.what());
        }
    } else {
        const uint64_t nbits = r.u64("lattice structure");
        if (nbits < uint64_t(lat.rootCount()) || (nbits + 7) / 8 > r.remaining())
            r.fail("attribute '" + name + "': lattice structure of " + std::to_string(nbits) +
                   " bits does not fit the section or the domain");
        const uint8_t* packed = r.take(size_t((nbits + 7) / 8), "lattice structure");
        bits.resize(static_cast<size_t>(nbits));
        for (size_t i = 0; i < bits.size(); ++i) bits[i] = (packed[i >> 3] >> (i & 7)) & 1;
    }
    // Evaluation only, roots small enough for the locator's map, and not a large mostly
    // coarse domain (TLattice::buildKeys' rule): the locator straight from the bits, with no
    // octree (the map and the keys are all the bricks need).
    std::unique_ptr<lattice::LeafLocator> locator;
    bool noOctree = false;
    if (evaluationOnly && lat.rootSize() <= lattice::LeafLocator::kMaxMappedRoot) {
        const lattice::IntBox d = lat.domain();
        const double points = double(d.hi[0] - d.lo[0] + 1) * double(d.hi[1] - d.lo[1] + 1) * double(d.hi[2] - d.lo[2] + 1);
        const size_t ones = size_t(std::count(bits.begin(), bits.end(), true));
        noOctree = points <= 64.0 * double(size_t(lat.rootCount()) + 7 * ones);
    }
    try {
        if (noOctree) locator.reset(new lattice::LeafLocator(lat, bits, /*threaded=*/true));
        else lat.setStructureBits(bits);
    } catch (const ValueError& e) {
        r.fail("attribute '" + name + "': " + e.what());
    }
    const size_t valuesStart = r.remaining();
    const uint64_t nanchor = r.u64("anchor count");
    const size_t vsize = prec == 0 ? 4 : 8;
    // Each stored value takes at least a bit (v2: zstd frames, at most 32768-fold) or its bytes (v1).
    if (version < 2 ? nanchor > r.remaining() / (vsize * size_t(nc)) : nanchor / 32768 > r.remaining())
        r.fail("attribute '" + name + "': " + std::to_string(nanchor) + " control points exceed the section");
    // Evaluation only: the anchors' keys suffice to decode the values and build the bricks,
    // and they come from the leaf locator that the bricks need anyway.
    if (noOctree) {
        lat.buildKeysWithoutOctree(*locator);
    } else if (evaluationOnly) {
        locator.reset(new lattice::LeafLocator(lat, /*threaded=*/true));
        lat.buildKeys(*locator, /*releaseOctree=*/true); // the read's peak memory otherwise
    } else {
        lat.build(/*elementAnchors=*/extraction == model::Extraction::Eager);
    }
    if (nanchor != lat.anchorCount())
        r.fail("attribute '" + name + "': " + std::to_string(nanchor) + " control points stored, the lattice has " +
               std::to_string(lat.anchorCount()));
    // Evaluation only: the bricks need the leaf locator and the keys; the octree goes before
    // the values are decoded, when the locator does not need it (the read's peak memory).
    std::vector<uint64_t> keys;
    const std::vector<uint64_t>* anchorKeys = &lat.anchorKeys();
    const lattice::Coord origin = lat.origin(), rootCounts = lat.rootCounts();
    const int32_t rootSize = lat.rootSize();
    const lattice::IntBox domain = lat.domain();
    if (evaluationOnly) {
        if (!locator->needsLattice()) {
            keys = lat.releaseAnchorKeys();
            anchorKeys = &keys;
            lat = lattice::TLattice();
        }
    }
    const size_t nvalues = size_t(nanchor) * size_t(nc);
    std::vector<double> values;
    double step = 0.0;
    if (coding == 1) {
        step = r.f64("quantisation step");
        if (!(step > 0.0) || !std::isfinite(step)) r.fail("attribute '" + name + "' has a bad quantisation step");
        const uint64_t n = r.varint("control values");
        if (n > r.remaining()) r.fail("truncated control values");
        const uint8_t* p = r.take(size_t(n), "control values");
        const std::vector<int64_t> k =
            decodeQuantised(*anchorKeys, domain, rootSize, nc, p, size_t(n), r.where() + ": attribute '" + name + "'");
        values.resize(nvalues);
        for (size_t i = 0; i < nvalues; ++i) values[i] = bg[i % size_t(nc)] + double(k[i]) * step;
    } else if (version >= 2) {
        const std::vector<uint8_t> planes = getFrame(r, nvalues * vsize, "control values");
        if (planes.size() != nvalues * vsize) r.fail("attribute '" + name + "': control values have the wrong size");
        if (prec == 0) {
            const std::vector<float> f = fromPlanes<float>(planes, nvalues);
            values.assign(f.begin(), f.end());
        } else {
            values = fromPlanes<double>(planes, nvalues);
        }
    } else {
        values.resize(nvalues);
        for (double& v : values) v = prec == 0 ? double(r.f32("control values")) : r.f64("control values");
    }
    for (double v : values)
        if (!std::isfinite(v)) r.fail("attribute '" + name + "' has a non-finite control value");
    const size_t statsStart = r.remaining();
    std::unique_ptr<model::Attribute> attr;
    try {
        if (evaluationOnly)
            attr.reset(new model::Attribute(model::Attribute::evaluationOnly(
                std::move(name), atype, *locator, anchorKeys == &keys ? std::move(keys) : *anchorKeys, origin,
                rootSize, rootCounts, std::move(bg),
                std::move(values), model::Precision(prec), step)));
        else
            attr.reset(new model::Attribute(std::move(name), atype, std::move(lat), std::move(bg), std::move(values),
                                            model::Precision(prec), /*threaded=*/true, extraction, step));
    } catch (const ValueError& e) {
        r.fail(e.what());
    }
    attr->setFitStats(readStats(r));
    if (layout) {
        layout->structureBytes = structureStart - valuesStart;
        layout->valueBytes = valuesStart - statsStart;
        layout->coding = coding == 1 ? "quantised" : "lossless";
        layout->quantisationStep = step;
    }
    return std::move(*attr);
}

} // namespace

uint32_t formatVersion(const uint8_t* data, size_t size, const std::string& source)
{
    Reader r(data, size, source);
    if (size < 8 || std::memcmp(data, kMagic, 8) != 0) r.fail("not a tsvdb model (bad magic number)");
    r.take(8, "magic");
    return r.u32("format version");
}

std::vector<uint8_t> serializeModel(const model::TSplineVolume& m, const WriteOptions& options)
{
    WriteOptions o = options;
    if (o.version == 0) o.version = m.activeBlocks().materialCount() > 0 ? 4 : 3;
    if (o.version < 1 || o.version > kFormatVersion)
        throw ValueError("cannot write .ts format version " + std::to_string(o.version));
    const bool v2 = o.version >= 2;
    Writer out;
    out.bytes(kMagic, 8);
    out.u32(o.version);
    {
        Writer h;
        for (int a = 0; a < 3; ++a) h.i32(m.origin()[a]);
        h.i32(m.rootSize());
        for (int a = 0; a < 3; ++a) h.i32(m.rootCounts()[a]);
        for (int i = 0; i < 4; ++i)
            for (int j = 0; j < 4; ++j) h.f64(m.indexToWorld()(i, j));
        h.u64(m.activeVoxelCount());
        h.u32(uint32_t(m.attributeCount()));
        section(out, "HEAD", h);
    }
    {
        Writer k;
        k.u8(uint8_t(m.activeBlocks().log2BlockSize()));
        const auto blocks = m.activeBlocks().sortedBlocks();
        k.u64(blocks.size());
        Writer deltas;
        openvdb::Coord prev(0);
        for (const auto& b : blocks) {
            for (int a = 0; a < 3; ++a) deltas.zigzag(int64_t(b[a]) - prev[a]);
            prev = b;
        }
        if (v2) putFrame(k, deltas.buf, o.zstdLevel);
        else k.bytes(deltas.buf.data(), deltas.buf.size());
        const model::ActiveBlocks& ab = m.activeBlocks();
        if (ab.hasVoxelMask() && o.version < 3)
            throw ValueError("the model has a voxel mask: format version " + std::to_string(o.version) +
                             " cannot hold it (use version 3)");
        if (ab.materialCount() > 0 && o.version < 4)
            throw ValueError("the model has materials: format version " + std::to_string(o.version) +
                             " cannot hold them (use version 4)");
        if (o.version >= 3 && ab.materialCount() > 0) {
            putFrame(k, std::vector<uint8_t>(), o.zstdLevel); // the labels imply the voxel mask
        } else if (o.version >= 3) {
            // The partial blocks: index in the block order (varint: the index minus the
            // previous partial block's, the first counted from -1) and the block's 512-bit
            // voxel mask (8 x u64).
            Writer vm;
            uint64_t partial = 0, prevIndex = 0;
            for (size_t i = 0; i < blocks.size(); ++i)
                if (ab.partialBlock(blocks[i])) ++partial;
            vm.varint(partial);
            for (size_t i = 0; i < blocks.size(); ++i)
                if (const auto* leaf = ab.partialBlock(blocks[i])) {
                    vm.varint(uint64_t(i) + 1 - prevIndex);
                    prevIndex = uint64_t(i) + 1;
                    const auto& mask = leaf->getValueMask();
                    for (openvdb::Index w = 0; w < mask.WORD_COUNT; ++w) vm.u64(mask.template getWord<uint64_t>(w));
                }
            putFrame(k, partial ? vm.buf : std::vector<uint8_t>(), o.zstdLevel);
        }
        if (o.version >= 4) {
            // Material labels (empty without materials): the count (varint), per block in block
            // order its label (u8; 0: the block holds several, or is partly unlabelled), then
            // per such block its 512 labels (u8, OpenVDB's leaf order; 0 where no material is).
            Writer lf;
            if (const model::LabelTree* labels = ab.labels()) {
                lf.varint(uint64_t(ab.materialCount()));
                std::vector<const model::LabelTree::LeafNodeType*> mixed;
                for (const auto& b : blocks) {
                    const openvdb::Coord o0 = ab.blockBox(b).min();
                    const auto* leaf = labels->probeConstLeaf(o0);
                    lf.u8(leaf ? 0 : uint8_t(labels->getValue(o0)));
                    if (leaf) mixed.push_back(leaf);
                }
                for (const auto* leaf : mixed)
                    for (openvdb::Index i = 0; i < leaf->SIZE; ++i) lf.u8(leaf->isValueOn(i) ? leaf->getValue(i) : 0);
            }
            putFrame(k, lf.buf, o.zstdLevel);
        }
        section(out, "MASK", k);
    }
    for (size_t i = 0; i < m.attributeCount(); ++i)
        for (size_t p = 0; p < m.partCount(); ++p) { // a model of materials: an ATTR per part, in order
            const model::Attribute& part = m.part(i, p);
            if (part.isEvaluationOnly())
                throw ValueError("attribute '" + part.name() +
                                 "' was read for evaluation only and holds no control values: read the model "
                                 "without ReadOptions::evaluationOnly to write it");
            if (!v2 && part.quantisationStep() > 0.0)
                throw ValueError("attribute '" + part.name() + "' is quantised: format version 1 cannot hold it");
            Writer a;
            if (v2) writeAttributeV2(a, part, o);
            else writeAttributeV1(a, part);
            section(out, "ATTR", a);
        }
    for (size_t i = 0; i < m.attributeCount(); ++i) {
        const std::vector<float>& be = m.attribute(i).blockErrors();
        if (be.empty()) continue;
        Writer e;
        e.u32(uint32_t(i));
        e.u64(be.size());
        if (v2) {
            // bfloat16 (8 significant bits, rounded to nearest even): the renderer only compares
            // these with thresholds, and the f32 planes took 8% of a fog model's file.
            std::vector<uint16_t> half(be.size());
            for (size_t b = 0; b < be.size(); ++b) {
                uint32_t bits;
                std::memcpy(&bits, &be[b], 4);
                half[b] = uint16_t((bits + 0x7FFFu + ((bits >> 16) & 1u)) >> 16);
            }
            putFrame(e, toPlanes(half), o.zstdLevel);
        } else {
            for (float v : be) e.f32(v);
        }
        section(out, "BERR", e);
    }
    {
        Writer t;
        t.u32(uint32_t(m.metadata().size()));
        for (const auto& kv : m.metadata()) {
            t.str(kv.first);
            t.str(kv.second);
        }
        if (v2) {
            Writer framed;
            putFrame(framed, t.buf, o.zstdLevel);
            section(out, "META", framed);
        } else {
            section(out, "META", t);
        }
    }
    section(out, "END ", Writer());
    return std::move(out.buf);
}

model::TSplineVolume deserializeModel(const uint8_t* data, size_t size, const std::string& source,
                                      const ReadOptions& options)
{
    Reader r(data, size, source);
    const uint32_t version = formatVersion(data, size, source);
    r.take(12, "header");
    if (version == 0) r.fail("invalid format version 0");
    if (version > kFormatVersion)
        r.fail("format version " + std::to_string(version) + " is newer than this build reads (" +
               std::to_string(kFormatVersion) + "); upgrade tsvdb");
    if (options.layout) *options.layout = FileLayout();

    std::unique_ptr<model::TSplineVolume> m;
    uint32_t expectAttrs = 0;
    bool haveMask = false, haveMeta = false, haveEnd = false;
    std::vector<model::Attribute> pending; // the parts read so far of a model of materials' attribute
    try {
        while (!haveEnd) {
            if (r.remaining() == 0) r.fail("truncated: no END section");
            const uint8_t* tagp = r.take(4, "section tag");
            char tag[5] = {char(tagp[0]), char(tagp[1]), char(tagp[2]), char(tagp[3]), 0};
            const uint64_t len = r.u64("section length");
            if (len > r.remaining() || r.remaining() - len < 4)
                r.fail(std::string("section ") + tag + " is truncated");
            const uint8_t* payload = r.take(size_t(len), "section");
            const uint32_t crc = r.u32("section checksum");
            if (crc != sectionCrc(tag, len, payload)) r.fail(std::string("checksum mismatch in section ") + tag);
            if (options.layout) options.layout->sections.push_back({tag, len + 16, -1});
            Reader s(payload, size_t(len), source + " (section " + tag + ")");
            const std::string t(tag);
            if (!m && t != "HEAD") r.fail("first section is " + t + ", expected HEAD");
            if (t == "HEAD") {
                if (m) r.fail("duplicate HEAD section");
                lattice::Coord origin, counts;
                for (int a = 0; a < 3; ++a) origin[a] = s.i32("domain origin");
                const int32_t rootSize = s.i32("root size");
                for (int a = 0; a < 3; ++a) counts[a] = s.i32("root counts");
                model::Mat4d mat;
                for (int i = 0; i < 4; ++i)
                    for (int j = 0; j < 4; ++j) mat(i, j) = s.finite("transform");
                const uint64_t nvox = s.u64("active voxel count");
                expectAttrs = s.u32("attribute count");
                if (expectAttrs > r.remaining()) r.fail("attribute count exceeds the file");
                try {
                    lattice::TLattice::checkDomain(origin, rootSize, counts);
                    m.reset(new model::TSplineVolume(origin, rootSize, counts));
                    m->setIndexToWorld(mat);
                } catch (const ValueError& e) {
                    r.fail(e.what());
                }
                m->setActiveVoxelCount(nvox);
            } else if (t == "MASK") {
                if (haveMask) r.fail("duplicate MASK section");
                haveMask = true;
                const uint8_t log2 = s.u8("block size");
                if (log2 > 12) r.fail("block size 2^" + std::to_string(log2) + " is out of range");
                model::ActiveBlocks blocks(log2);
                const uint64_t n = s.u64("block count");
                std::vector<uint8_t> deltas;
                if (version >= 2) {
                    if (n / 32768 > s.remaining()) r.fail("block count " + std::to_string(n) + " exceeds the section");
                    deltas = getFrame(s, 30 * n, "active blocks");
                    if (deltas.size() < 3 * n) r.fail("active block list is shorter than its count");
                } else if (n > s.remaining() / 3) {
                    r.fail("block count " + std::to_string(n) + " exceeds the section");
                }
                Reader d = version >= 2 ? Reader(deltas.data(), deltas.size(), source + " (section MASK)") : s;
                int64_t prev[3] = {0, 0, 0};
                for (uint64_t i = 0; i < n; ++i) {
                    openvdb::Coord b;
                    for (int a = 0; a < 3; ++a) {
                        const int64_t v = prev[a] + d.zigzag("block coordinates");
                        if (v < INT32_MIN / 8 || v > INT32_MAX / 8) r.fail("block coordinate out of range");
                        b[a] = int32_t(v);
                        prev[a] = v;
                    }
                    blocks.setActive(b);
                }
                if (version >= 2 && d.remaining() != 0) r.fail("active block list has trailing bytes");
                if (version < 2) s = d;
                if (version >= 3) {
                    const std::vector<uint8_t> raw = getFrame(s, 66 * n + 10, "voxel mask");
                    if (!raw.empty()) {
                        Reader vm(raw.data(), raw.size(), source + " (section MASK, voxel mask)");
                        const uint64_t partial = vm.varint("partial block count");
                        if (partial == 0 || partial > n) r.fail("partial block count " + std::to_string(partial) +
                                                                " is out of range");
                        const std::vector<openvdb::Coord> sorted = blocks.sortedBlocks();
                        openvdb::MaskTree::Ptr voxels(new openvdb::MaskTree(false));
                        std::vector<uint8_t> isPartial(size_t(n), 0);
                        uint64_t next = 0; // smallest index the next partial block may have
                        for (uint64_t p = 0; p < partial; ++p) {
                            const uint64_t delta = vm.varint("partial block index");
                            if (delta == 0 || delta > n - next) r.fail("partial block index out of range");
                            const uint64_t i = next + delta - 1;
                            next = i + 1;
                            isPartial[size_t(i)] = 1;
                            auto* leaf = voxels->touchLeaf(blocks.blockBox(sorted[size_t(i)]).min());
                            auto& mask = leaf->getValueMask();
                            for (openvdb::Index w = 0; w < mask.WORD_COUNT; ++w)
                                mask.template getWord<uint64_t>(w) = vm.u64("voxel mask");
                            if (mask.isOff()) r.fail("a partial block of the voxel mask has no active voxel");
                        }
                        if (vm.remaining() != 0) r.fail("voxel mask has trailing bytes");
                        for (size_t i = 0; i < sorted.size(); ++i)
                            if (!isPartial[i]) voxels->addTile(1, blocks.blockBox(sorted[i]).min(), true, true);
                        blocks.setVoxelMask(std::move(voxels));
                    }
                }
                if (version >= 4) {
                    const std::vector<uint8_t> raw = getFrame(s, 514 * n + 10, "material labels");
                    if (!raw.empty()) {
                        if (blocks.hasVoxelMask()) r.fail("a model of materials has a voxel mask besides its labels");
                        Reader lf(raw.data(), raw.size(), source + " (section MASK, material labels)");
                        const uint64_t count = lf.varint("material count");
                        if (count < 1 || count > uint64_t(model::kMaxMaterials))
                            r.fail("material count " + std::to_string(count) + " is out of range");
                        const std::vector<openvdb::Coord> sorted = blocks.sortedBlocks();
                        model::LabelTree::Ptr labels(new model::LabelTree(0));
                        std::vector<size_t> mixed;
                        for (size_t i = 0; i < sorted.size(); ++i) {
                            const uint8_t l = lf.u8("block label");
                            if (l > count) r.fail("block label " + std::to_string(int(l)) + " exceeds the material count");
                            if (l == 0) mixed.push_back(i);
                            else labels->addTile(1, blocks.blockBox(sorted[i]).min(), l, true);
                        }
                        if (mixed.size() > lf.remaining() / 512) r.fail("material labels are truncated");
                        for (size_t i : mixed) {
                            auto* leaf = labels->touchLeaf(blocks.blockBox(sorted[i]).min());
                            const uint8_t* v = lf.take(512, "voxel labels");
                            bool any = false;
                            for (openvdb::Index j = 0; j < 512; ++j) {
                                if (v[j] > count) r.fail("voxel label " + std::to_string(int(v[j])) +
                                                         " exceeds the material count");
                                if (v[j]) leaf->setValueOn(j, v[j]);
                                else leaf->setValueOff(j, 0);
                                any = any || v[j];
                            }
                            if (!any) r.fail("an active block holds no labelled voxel");
                        }
                        if (lf.remaining() != 0) r.fail("material labels have trailing bytes");
                        blocks.setLabelsForBlocks(std::move(labels), int(count));
                    }
                }
                m->activeBlocks() = std::move(blocks);
            } else if (t == "ATTR") {
                // A model of materials has an ATTR per part, an attribute's parts in a row.
                if (version >= 4 && !haveMask) r.fail("ATTR section before MASK");
                if (m->attributeCount() >= expectAttrs) r.fail("more attributes than HEAD declares");
                FileLayout::Attribute* lay = nullptr;
                FileLayout::Attribute partLay;
                if (options.layout) {
                    options.layout->sections.back().attribute = int(m->attributeCount());
                    if (pending.empty()) options.layout->attributes.emplace_back();
                    lay = &partLay;
                }
                model::Attribute a = readAttribute(s, *m, version, options, lay);
                if (options.layout) {
                    FileLayout::Attribute& al = options.layout->attributes.back();
                    al.structureBytes += partLay.structureBytes;
                    al.valueBytes += partLay.valueBytes;
                    if (pending.empty()) {
                        al.coding = partLay.coding;
                        al.quantisationStep = partLay.quantisationStep;
                    }
                }
                if (pending.empty() && m->findAttribute(a.name()) >= 0) r.fail("duplicate attribute '" + a.name() + "'");
                pending.push_back(std::move(a));
                if (pending.size() == m->partCount()) {
                    m->addAttribute(std::move(pending));
                    pending.clear();
                }
            } else if (t == "BERR") {
                const uint32_t ai = s.u32("attribute index");
                if (ai >= m->attributeCount()) r.fail("BERR names attribute " + std::to_string(ai) + ", which does not exist");
                if (options.layout) options.layout->sections.back().attribute = int(ai);
                const uint64_t n = s.u64("block error count");
                if (n != m->activeBlocks().count())
                    r.fail("BERR has " + std::to_string(n) + " block errors for " +
                           std::to_string(m->activeBlocks().count()) + " active blocks");
                std::vector<float> be;
                if (version >= 2) {
                    const std::vector<uint8_t> planes = getFrame(s, 2 * n, "block errors");
                    if (planes.size() != 2 * n) r.fail("block errors have the wrong size");
                    const std::vector<uint16_t> half = fromPlanes<uint16_t>(planes, size_t(n));
                    be.resize(half.size());
                    for (size_t b = 0; b < half.size(); ++b) {
                        const uint32_t bits = uint32_t(half[b]) << 16;
                        std::memcpy(&be[b], &bits, 4);
                    }
                } else {
                    if (n > s.remaining() / 4) r.fail("block error count exceeds the section");
                    be.resize(static_cast<size_t>(n));
                    for (auto& v : be) v = s.f32("block error");
                }
                for (float v : be)
                    if (!(v >= 0.0f) || !std::isfinite(v)) r.fail("block error is negative or not finite");
                m->attribute(ai).setBlockErrors(std::move(be));
            } else if (t == "META") {
                if (haveMeta) r.fail("duplicate META section");
                haveMeta = true;
                std::vector<uint8_t> raw;
                if (version >= 2) raw = getFrame(s, uint64_t(1) << 32, "metadata");
                Reader md = version >= 2 ? Reader(raw.data(), raw.size(), source + " (section META)") : s;
                const uint32_t n = md.u32("metadata count");
                if (uint64_t(n) * 8 > md.remaining()) r.fail("metadata count exceeds the section");
                for (uint32_t i = 0; i < n; ++i) {
                    std::string k = md.str("metadata key");
                    std::string v = md.str("metadata value", size_t(1) << 30);
                    m->metadata().emplace_back(std::move(k), std::move(v));
                }
                if (md.remaining() != 0) r.fail("metadata has trailing bytes");
                if (version < 2) s = md;
            } else if (t == "END ") {
                haveEnd = true;
                continue;
            } else {
                continue; // unknown section from a compatible writer: skip
            }
            if (s.remaining() != 0) r.fail(std::string("section ") + tag + " has trailing bytes");
        }
    } catch (const FormatError&) {
        throw;
    } catch (const Exception& e) {
        r.fail(e.what());
    }
    if (!haveMask) r.fail("missing MASK section");
    if (!pending.empty())
        r.fail("attribute '" + pending.front().name() + "' has " + std::to_string(pending.size()) + " of its " +
               std::to_string(m->partCount()) + " parts");
    if (m->attributeCount() != expectAttrs)
        r.fail("HEAD declares " + std::to_string(expectAttrs) + " attributes, found " +
               std::to_string(m->attributeCount()));
    if (r.remaining() != 0) r.fail("trailing data after END");
    return std::move(*m);
}

namespace detail {

std::string tempPathFor(const std::string& path)
{
    static std::atomic<unsigned> counter{0};
    return path + ".tmp." + std::to_string(::getpid()) + "." + std::to_string(counter++);
}

void removeQuietly(const std::string& path) { std::remove(path.c_str()); }

void removeStaleTemps(const std::string& path)
{
    namespace fs = std::filesystem;
    std::error_code ec;
    const fs::path target(path);
    const std::string prefix = target.filename().string() + ".tmp.";
    const fs::path dir = target.has_parent_path() ? target.parent_path() : fs::path(".");
    for (fs::directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) {
        const std::string name = it->path().filename().string();
        if (name.compare(0, prefix.size(), prefix) != 0) continue;
        // PID.N, both decimal
        const std::string rest = name.substr(prefix.size());
        const size_t dot = rest.find('.');
        if (dot == 0 || dot == std::string::npos || dot + 1 == rest.size() ||
            rest.find_first_not_of("0123456789.") != std::string::npos || rest.find('.', dot + 1) != std::string::npos)
            continue;
        const long pid = std::strtol(rest.substr(0, dot).c_str(), nullptr, 10);
        if (pid <= 0 || pid == long(::getpid())) continue;
        if (::kill(pid_t(pid), 0) == 0 || errno != ESRCH) continue; // running (or not ours to judge)
        std::error_code rm;
        fs::remove(it->path(), rm);
    }
}

void commitTemp(const std::string& tmp, const std::string& path)
{
    if (std::rename(tmp.c_str(), path.c_str()) != 0)
        throw IoError(path + ": cannot rename temporary file into place: " + std::strerror(errno));
}

} // namespace detail

void writeFileAtomic(const std::string& path, const void* data, size_t size)
{
    writeAtomicVia(path, [&](const std::string& tmp) {
        FILE* f = std::fopen(tmp.c_str(), "wb");
        if (!f) throw IoError(path + ": cannot write: " + std::strerror(errno));
        const bool ok = std::fwrite(data, 1, size, f) == size && std::fflush(f) == 0 &&
                        ::fsync(::fileno(f)) == 0;
        const int err = errno;
        if (std::fclose(f) != 0 || !ok)
            throw IoError(path + ": write failed: " + std::strerror(ok ? errno : err));
    });
}

std::vector<uint8_t> readFileBytes(const std::string& path)
{
    struct stat st;
    if (::stat(path.c_str(), &st) != 0) throw IoError(path + ": cannot open: " + std::strerror(errno));
    if (!S_ISREG(st.st_mode)) throw IoError(path + ": not a regular file");
    std::ifstream in(path, std::ios::binary);
    if (!in) throw IoError(path + ": cannot open: " + std::strerror(errno));
    std::vector<uint8_t> buf(size_t(st.st_size));
    if (!buf.empty() && !in.read(reinterpret_cast<char*>(buf.data()), std::streamsize(buf.size())))
        throw IoError(path + ": read failed");
    return buf;
}

void writeModel(const model::TSplineVolume& m, const std::string& path, const WriteOptions& options)
{
    const std::vector<uint8_t> bytes = serializeModel(m, options);
    writeFileAtomic(path, bytes.data(), bytes.size());
}

model::TSplineVolume readModel(const std::string& path, const ReadOptions& options)
{
    const std::vector<uint8_t> bytes = readFileBytes(path);
    return deserializeModel(bytes.data(), bytes.size(), path, options);
}

} // namespace io
} // namespace tsvdb
