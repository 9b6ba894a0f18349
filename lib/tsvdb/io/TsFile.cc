// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/TsFile.h>

#include <tsvdb/Exception.h>

#include <zlib.h>

#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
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
    void varint(uint64_t v)
    {
        while (v >= 0x80) {
            buf.push_back(uint8_t(v | 0x80));
            v >>= 7;
        }
        buf.push_back(uint8_t(v));
    }
    void zigzag(int64_t v) { varint((uint64_t(v) << 1) ^ uint64_t(v >> 63)); }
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
    uint64_t varint(const char* what)
    {
        uint64_t v = 0;
        for (int shift = 0; shift < 64; shift += 7) {
            const uint8_t b = u8(what);
            v |= uint64_t(b & 0x7f) << shift;
            if (!(b & 0x80)) return v;
        }
        fail(std::string("overlong varint in ") + what);
    }
    int64_t zigzag(const char* what)
    {
        const uint64_t u = varint(what);
        return int64_t(u >> 1) ^ -int64_t(u & 1);
    }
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

void writeAttribute(Writer& w, const model::Attribute& a)
{
    w.str(a.name());
    w.u8(uint8_t(a.type()));
    w.u8(uint8_t(a.precision()));
    for (double b : a.background()) w.f64(b);
    const std::vector<bool> bits = a.lattice().structureBits();
    w.u64(bits.size());
    std::vector<uint8_t> packed((bits.size() + 7) / 8, 0);
    for (size_t i = 0; i < bits.size(); ++i)
        if (bits[i]) packed[i >> 3] = uint8_t(packed[i >> 3] | (1u << (i & 7)));
    w.bytes(packed.data(), packed.size());
    w.u64(a.lattice().anchorCount());
    for (double v : a.controlValues()) {
        if (a.precision() == model::Precision::Float32) w.f32(float(v));
        else w.f64(v);
    }
    writeStats(w, a.fitStats());
}

model::Attribute readAttribute(Reader& r, const model::TSplineVolume& m, model::Extraction extraction)
{
    std::string name = r.str("attribute name");
    if (name.empty()) r.fail("empty attribute name");
    const uint8_t type = r.u8("attribute type");
    if (type > 1) r.fail("attribute '" + name + "' has unknown type " + std::to_string(type));
    const uint8_t prec = r.u8("attribute precision");
    if (prec > 1) r.fail("attribute '" + name + "' has unknown precision " + std::to_string(prec));
    const auto atype = model::AttributeType(type);
    const int nc = model::channelCount(atype);
    std::vector<double> bg(static_cast<size_t>(nc));
    for (double& b : bg) b = r.finite("attribute background");

    lattice::TLattice lat = m.makeLattice();
    const uint64_t nbits = r.u64("lattice structure");
    if (nbits < uint64_t(lat.rootCount()) || (nbits + 7) / 8 > r.remaining())
        r.fail("attribute '" + name + "': lattice structure of " + std::to_string(nbits) +
               " bits does not fit the section or the domain");
    const uint8_t* packed = r.take(size_t((nbits + 7) / 8), "lattice structure");
    std::vector<bool> bits(static_cast<size_t>(nbits));
    for (size_t i = 0; i < bits.size(); ++i) bits[i] = (packed[i >> 3] >> (i & 7)) & 1;
    try {
        lat.setStructureBits(bits);
    } catch (const ValueError& e) {
        r.fail("attribute '" + name + "': " + e.what());
    }
    const uint64_t nanchor = r.u64("anchor count");
    const size_t vsize = prec == 0 ? 4 : 8;
    if (nanchor > r.remaining() / (vsize * size_t(nc)))
        r.fail("attribute '" + name + "': " + std::to_string(nanchor) + " control points exceed the section");
    lat.build(/*elementAnchors=*/extraction == model::Extraction::Eager);
    if (nanchor != lat.anchorCount())
        r.fail("attribute '" + name + "': " + std::to_string(nanchor) + " control points stored, the lattice has " +
               std::to_string(lat.anchorCount()));
    std::vector<double> values(size_t(nanchor) * size_t(nc));
    for (double& v : values) {
        v = prec == 0 ? double(r.f32("control values")) : r.f64("control values");
        if (!std::isfinite(v)) r.fail("attribute '" + name + "' has a non-finite control value");
    }
    model::Attribute attr(std::move(name), atype, std::move(lat), std::move(bg), std::move(values),
                          model::Precision(prec), /*threaded=*/true, extraction);
    attr.setFitStats(readStats(r));
    return attr;
}

} // namespace

uint32_t formatVersion(const uint8_t* data, size_t size, const std::string& source)
{
    Reader r(data, size, source);
    if (size < 8 || std::memcmp(data, kMagic, 8) != 0) r.fail("not a tsvdb model (bad magic number)");
    r.take(8, "magic");
    return r.u32("format version");
}

std::vector<uint8_t> serializeModel(const model::TSplineVolume& m)
{
    Writer out;
    out.bytes(kMagic, 8);
    out.u32(kFormatVersion);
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
        openvdb::Coord prev(0);
        for (const auto& b : blocks) {
            for (int a = 0; a < 3; ++a) k.zigzag(int64_t(b[a]) - prev[a]);
            prev = b;
        }
        section(out, "MASK", k);
    }
    for (size_t i = 0; i < m.attributeCount(); ++i) {
        Writer a;
        writeAttribute(a, m.attribute(i));
        section(out, "ATTR", a);
    }
    for (size_t i = 0; i < m.attributeCount(); ++i) {
        const std::vector<float>& be = m.attribute(i).blockErrors();
        if (be.empty()) continue;
        Writer e;
        e.u32(uint32_t(i));
        e.u64(be.size());
        for (float v : be) e.f32(v);
        section(out, "BERR", e);
    }
    {
        Writer t;
        t.u32(uint32_t(m.metadata().size()));
        for (const auto& kv : m.metadata()) {
            t.str(kv.first);
            t.str(kv.second);
        }
        section(out, "META", t);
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

    std::unique_ptr<model::TSplineVolume> m;
    uint32_t expectAttrs = 0;
    bool haveMask = false, haveMeta = false, haveEnd = false;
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
                if (n > s.remaining() / 3) r.fail("block count " + std::to_string(n) + " exceeds the section");
                int64_t prev[3] = {0, 0, 0};
                for (uint64_t i = 0; i < n; ++i) {
                    openvdb::Coord b;
                    for (int a = 0; a < 3; ++a) {
                        const int64_t v = prev[a] + s.zigzag("block coordinates");
                        if (v < INT32_MIN / 8 || v > INT32_MAX / 8) r.fail("block coordinate out of range");
                        b[a] = int32_t(v);
                        prev[a] = v;
                    }
                    blocks.setActive(b);
                }
                m->activeBlocks() = std::move(blocks);
            } else if (t == "ATTR") {
                if (m->attributeCount() >= expectAttrs) r.fail("more attributes than HEAD declares");
                model::Attribute a = readAttribute(s, *m, options.extraction);
                if (m->findAttribute(a.name()) >= 0) r.fail("duplicate attribute '" + a.name() + "'");
                m->addAttribute(std::move(a));
            } else if (t == "BERR") {
                const uint32_t ai = s.u32("attribute index");
                if (ai >= m->attributeCount()) r.fail("BERR names attribute " + std::to_string(ai) + ", which does not exist");
                const uint64_t n = s.u64("block error count");
                if (n != m->activeBlocks().count())
                    r.fail("BERR has " + std::to_string(n) + " block errors for " +
                           std::to_string(m->activeBlocks().count()) + " active blocks");
                if (n > s.remaining() / 4) r.fail("block error count exceeds the section");
                std::vector<float> be(static_cast<size_t>(n));
                for (auto& v : be) {
                    v = s.f32("block error");
                    if (!(v >= 0.0f) || !std::isfinite(v)) r.fail("block error is negative or not finite");
                }
                m->attribute(ai).setBlockErrors(std::move(be));
            } else if (t == "META") {
                if (haveMeta) r.fail("duplicate META section");
                haveMeta = true;
                const uint32_t n = s.u32("metadata count");
                if (uint64_t(n) * 8 > s.remaining()) r.fail("metadata count exceeds the section");
                for (uint32_t i = 0; i < n; ++i) {
                    std::string k = s.str("metadata key");
                    std::string v = s.str("metadata value", size_t(1) << 30);
                    m->metadata().emplace_back(std::move(k), std::move(v));
                }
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

void writeModel(const model::TSplineVolume& m, const std::string& path)
{
    const std::vector<uint8_t> bytes = serializeModel(m);
    writeFileAtomic(path, bytes.data(), bytes.size());
}

model::TSplineVolume readModel(const std::string& path, const ReadOptions& options)
{
    const std::vector<uint8_t> bytes = readFileBytes(path);
    return deserializeModel(bytes.data(), bytes.size(), path, options);
}

} // namespace io
} // namespace tsvdb
