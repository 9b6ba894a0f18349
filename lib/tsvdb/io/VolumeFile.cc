// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/VolumeFile.h>

#include <tsvdb/Exception.h>

#include <zlib.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <map>
#include <sstream>
#include <sys/stat.h>

namespace tsvdb {
namespace io {

SampleType sampleTypeFromName(const std::string& n)
{
    static const std::map<std::string, SampleType> names = {
        {"uint8", SampleType::UInt8},     {"int8", SampleType::Int8},       {"uint16", SampleType::UInt16},
        {"int16", SampleType::Int16},     {"uint32", SampleType::UInt32},   {"int32", SampleType::Int32},
        {"float32", SampleType::Float32}, {"float64", SampleType::Float64},
    };
    const auto it = names.find(n);
    if (it == names.end())
        throw ValueError("unknown sample type '" + n + "' (expected uint8, int8, uint16, int16, uint32, int32, float32 or float64)");
    return it->second;
}

size_t sampleBytes(SampleType t)
{
    switch (t) {
    case SampleType::UInt8: case SampleType::Int8: return 1;
    case SampleType::UInt16: case SampleType::Int16: return 2;
    case SampleType::UInt32: case SampleType::Int32: case SampleType::Float32: return 4;
    case SampleType::Float64: return 8;
    }
    return 1;
}

namespace {

bool hostBigEndian()
{
    const uint16_t x = 1;
    uint8_t b;
    std::memcpy(&b, &x, 1);
    return b == 0;
}

uint64_t fileSize(const std::string& path)
{
    struct stat st;
    if (::stat(path.c_str(), &st) != 0) throw IoError(path + ": cannot open (" + std::strerror(errno) + ")");
    if (!S_ISREG(st.st_mode)) throw IoError(path + ": not a regular file");
    return uint64_t(st.st_size);
}

int64_t checkedVoxels(const std::array<int64_t, 3>& d, const std::string& path)
{
    for (int64_t v : d)
        if (v < 1 || v > (int64_t(1) << 24)) throw FormatError(path + ": dimension " + std::to_string(v) + " is out of range");
    if (d[0] > kMaxVoxels / d[1] || d[0] * d[1] > kMaxVoxels / d[2]) // checked before multiplying out
        throw FormatError(path + ": " + std::to_string(d[0]) + "x" + std::to_string(d[1]) + "x" + std::to_string(d[2]) +
                          " voxels is more than this reader accepts");
    return d[0] * d[1] * d[2];
}

/// Decode n samples of type t from bytes into floats (applying slope/intercept).
void decode(const uint8_t* src, size_t n, SampleType t, bool bigEndian, double slope, double inter, float* out)
{
    const size_t b = sampleBytes(t);
    const bool swap = bigEndian != hostBigEndian() && b > 1;
    uint8_t tmp[8];
    for (size_t i = 0; i < n; ++i) {
        const uint8_t* p = src + i * b;
        if (swap) {
            for (size_t k = 0; k < b; ++k) tmp[k] = p[b - 1 - k];
            p = tmp;
        }
        double v = 0;
        switch (t) {
        case SampleType::UInt8: v = p[0]; break;
        case SampleType::Int8: v = int8_t(p[0]); break;
        case SampleType::UInt16: { uint16_t x; std::memcpy(&x, p, 2); v = x; break; }
        case SampleType::Int16: { int16_t x; std::memcpy(&x, p, 2); v = x; break; }
        case SampleType::UInt32: { uint32_t x; std::memcpy(&x, p, 4); v = x; break; }
        case SampleType::Int32: { int32_t x; std::memcpy(&x, p, 4); v = x; break; }
        case SampleType::Float32: { float x; std::memcpy(&x, p, 4); v = x; break; }
        case SampleType::Float64: { double x; std::memcpy(&x, p, 8); v = x; break; }
        }
        out[i] = float(v * slope + inter);
    }
}

std::vector<uint8_t> readRange(const std::string& path, uint64_t offset, uint64_t bytes)
{
    std::ifstream in(path, std::ios::binary);
    if (!in) throw IoError(path + ": cannot open");
    in.seekg(std::streamoff(offset));
    std::vector<uint8_t> buf(static_cast<size_t>(bytes));
    in.read(reinterpret_cast<char*>(buf.data()), std::streamsize(bytes));
    if (uint64_t(in.gcount()) != bytes) throw FormatError(path + ": truncated data");
    return buf;
}

/// The first @a want bytes of a gzip file, inflated.
std::vector<uint8_t> gunzip(const std::string& path, uint64_t want)
{
    fileSize(path); // a clear error for missing files and folders
    gzFile f = gzopen(path.c_str(), "rb");
    if (!f) throw IoError(path + ": cannot open");
    std::vector<uint8_t> out;
    // Grow as data arrives: never allocate what the header claims before it exists.
    const size_t kChunk = size_t(1) << 22;
    uint64_t got = 0;
    while (got < want) {
        const size_t n = size_t(std::min<uint64_t>(kChunk, want - got));
        out.resize(size_t(got) + n);
        const int r = gzread(f, out.data() + got, unsigned(n));
        if (r < 0) {
            gzclose(f);
            throw FormatError(path + ": corrupt gzip data");
        }
        got += uint64_t(r);
        if (r == 0) break;
    }
    gzclose(f);
    if (got < want)
        throw FormatError(path + ": the header claims " + std::to_string(want) + " bytes of data, the file holds " +
                          std::to_string(got));
    return out;
}

std::string trim(const std::string& s)
{
    size_t a = 0, b = s.size();
    while (a < b && std::isspace(static_cast<unsigned char>(s[a]))) ++a;
    while (b > a && std::isspace(static_cast<unsigned char>(s[b - 1]))) --b;
    return s.substr(a, b - a);
}

std::string lower(std::string s)
{
    std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return char(std::tolower(c)); });
    return s;
}

SampleType nrrdType(const std::string& t, const std::string& path)
{
    const std::string s = lower(t);
    if (s == "uchar" || s == "unsigned char" || s == "uint8" || s == "uint8_t") return SampleType::UInt8;
    if (s == "signed char" || s == "int8" || s == "int8_t" || s == "char") return SampleType::Int8;
    if (s == "ushort" || s == "unsigned short" || s == "unsigned short int" || s == "uint16" || s == "uint16_t")
        return SampleType::UInt16;
    if (s == "short" || s == "short int" || s == "signed short" || s == "signed short int" || s == "int16" || s == "int16_t")
        return SampleType::Int16;
    if (s == "uint" || s == "unsigned int" || s == "uint32" || s == "uint32_t") return SampleType::UInt32;
    if (s == "int" || s == "signed int" || s == "int32" || s == "int32_t") return SampleType::Int32;
    if (s == "float") return SampleType::Float32;
    if (s == "double") return SampleType::Float64;
    throw FormatError(path + ": unsupported NRRD type '" + t + "'");
}

std::vector<double> numbers(const std::string& s, const std::string& what, const std::string& path)
{
    std::vector<double> v;
    std::string t = s;
    for (char& c : t)
        if (c == '(' || c == ')' || c == ',') c = ' ';
    std::istringstream is(t);
    std::string tok;
    while (is >> tok) {
        if (tok == "none" || tok == "nan") {
            v.push_back(NAN);
            continue;
        }
        size_t used = 0;
        double x;
        try {
            x = std::stod(tok, &used);
        } catch (const std::exception&) {
            used = 0;
        }
        if (used != tok.size()) throw FormatError(path + ": bad number '" + tok + "' in NRRD field " + what);
        v.push_back(x);
    }
    return v;
}

} // namespace

DenseVolume readRaw(const std::string& path, const RawSpec& spec)
{
    const int64_t n = checkedVoxels(spec.dims, path);
    const uint64_t need = spec.offset + uint64_t(n) * sampleBytes(spec.type);
    const uint64_t have = fileSize(path);
    if (have != need)
        throw FormatError(path + ": " + std::to_string(spec.dims[0]) + "x" + std::to_string(spec.dims[1]) + "x" +
                          std::to_string(spec.dims[2]) + " samples need " + std::to_string(need) + " bytes, the file has " +
                          std::to_string(have));
    for (double s : spec.spacing)
        if (!(s > 0.0) || !std::isfinite(s)) throw ValueError("spacing must be positive");
    const std::vector<uint8_t> bytes = readRange(path, spec.offset, need - spec.offset);
    DenseVolume v;
    v.dims = spec.dims;
    v.values.resize(size_t(n));
    decode(bytes.data(), size_t(n), spec.type, spec.bigEndian, 1.0, 0.0, v.values.data());
    v.indexToWorld.setToScale(openvdb::math::Vec3d(spec.spacing[0], spec.spacing[1], spec.spacing[2]));
    return v;
}

DenseVolume readNrrd(const std::string& path)
{
    std::ifstream in(path, std::ios::binary);
    if (!in) throw IoError(path + ": cannot open");
    std::string line;
    if (!std::getline(in, line) || line.rfind("NRRD000", 0) != 0) throw FormatError(path + ": not a NRRD file (no NRRD000x magic)");
    std::map<std::string, std::string> f;
    size_t headerBytes = line.size() + 1;
    int lines = 0;
    while (std::getline(in, line)) {
        headerBytes += line.size() + 1;
        if (++lines > 10000) throw FormatError(path + ": NRRD header too long");
        if (!line.empty() && line.back() == '\r') line.pop_back();
        if (line.empty()) break; // end of header (attached data follows)
        if (line[0] == '#') continue;
        const size_t c = line.find(':');
        if (c == std::string::npos) throw FormatError(path + ": bad NRRD header line '" + line + "'");
        std::string key = lower(trim(line.substr(0, c)));
        std::string val = line.substr(c + 1);
        if (!val.empty() && val[0] == '=') continue; // key:=value pairs
        f[key] = trim(val);
    }
    auto need = [&](const char* k) -> const std::string& {
        const auto it = f.find(k);
        if (it == f.end()) throw FormatError(path + ": NRRD header lacks '" + std::string(k) + "'");
        return it->second;
    };
    const SampleType type = nrrdType(need("type"), path);
    const std::vector<double> dimv = numbers(need("dimension"), "dimension", path);
    const std::vector<double> sizes = numbers(need("sizes"), "sizes", path);
    if (dimv.size() != 1 || dimv[0] != double(sizes.size())) throw FormatError(path + ": NRRD dimension and sizes disagree");
    // 3-D scalar; a leading axis of size 1 is allowed (e.g. 1x X x Y x Z).
    std::vector<double> sz = sizes;
    size_t skipAxes = 0;
    while (sz.size() > 3 && sz.front() == 1) {
        sz.erase(sz.begin());
        ++skipAxes;
    }
    if (sz.size() != 3) throw FormatError(path + ": only 3-D scalar NRRD volumes are supported (sizes " + need("sizes") + ")");
    std::array<int64_t, 3> dims;
    for (int a = 0; a < 3; ++a) {
        // (range first: converting an out-of-range double to an integer is undefined)
        if (!(sz[size_t(a)] >= 1 && sz[size_t(a)] <= double(kMaxVoxels)) || sz[size_t(a)] != std::floor(sz[size_t(a)]))
            throw FormatError(path + ": bad NRRD size");
        dims[size_t(a)] = int64_t(sz[size_t(a)]);
    }
    const int64_t n = checkedVoxels(dims, path);
    const std::string enc = lower(need("encoding"));
    bool big = hostBigEndian();
    if (f.count("endian")) big = lower(f["endian"]) == "big";
    const uint64_t bytes = uint64_t(n) * sampleBytes(type);

    // Geometry: space directions (+ origin), else spacings.
    openvdb::math::Mat4d M = openvdb::math::Mat4d::identity();
    if (f.count("space directions")) {
        std::vector<double> d = numbers(f["space directions"], "space directions", path);
        d.erase(std::remove_if(d.begin(), d.end(), [](double x) { return std::isnan(x); }), d.end());
        if (d.size() != 9) throw FormatError(path + ": NRRD space directions must give three 3-vectors");
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) M(r, c) = d[size_t(r * 3 + c)];
        if (f.count("space origin")) {
            const std::vector<double> o = numbers(f["space origin"], "space origin", path);
            if (o.size() != 3) throw FormatError(path + ": NRRD space origin must be a 3-vector");
            M.setTranslation(openvdb::math::Vec3d(o[0], o[1], o[2]));
        }
    } else if (f.count("spacings")) {
        std::vector<double> s = numbers(f["spacings"], "spacings", path);
        s.erase(s.begin(), s.begin() + ptrdiff_t(std::min(skipAxes, s.size())));
        if (s.size() != 3) throw FormatError(path + ": NRRD spacings must have one value per axis");
        for (int a = 0; a < 3; ++a) {
            if (!(s[size_t(a)] > 0.0)) throw FormatError(path + ": NRRD spacings must be positive");
            M(a, a) = s[size_t(a)];
        }
    }
    if (std::abs(M.getMat3().det()) < 1e-300) throw FormatError(path + ": NRRD geometry is singular");

    std::string dataPath = path;
    uint64_t dataOffset = headerBytes;
    std::string df = f.count("data file") ? f["data file"] : (f.count("datafile") ? f["datafile"] : "");
    if (!df.empty()) {
        if (df.rfind("LIST", 0) == 0 || df.find('%') != std::string::npos)
            throw FormatError(path + ": multi-file NRRD data is not supported");
        const size_t slash = path.find_last_of('/');
        dataPath = (df[0] == '/' || slash == std::string::npos) ? df : path.substr(0, slash + 1) + df;
        dataOffset = 0;
    }
    if (f.count("byte skip")) {
        const std::vector<double> b = numbers(f["byte skip"], "byte skip", path);
        if (b.size() != 1 || b[0] < 0) throw FormatError(path + ": unsupported byte skip");
        dataOffset += uint64_t(b[0]);
    }
    std::vector<uint8_t> raw;
    if (enc == "raw") {
        const uint64_t have = fileSize(dataPath);
        if (have < dataOffset || have - dataOffset < bytes)
            throw FormatError(dataPath + ": the NRRD header claims " + std::to_string(bytes) + " bytes of data, the file holds " +
                              std::to_string(have > dataOffset ? have - dataOffset : 0));
        raw = readRange(dataPath, dataOffset, bytes);
    } else if (enc == "gzip" || enc == "gz") {
        // The gzip stream starts after the header (attached) or at the data file's start.
        if (dataPath == path) {
            const uint64_t have = fileSize(path);
            const std::vector<uint8_t> comp = readRange(path, dataOffset, have - std::min(have, dataOffset));
            z_stream zs{};
            if (inflateInit2(&zs, 16 + MAX_WBITS) != Z_OK) throw FormatError(path + ": zlib init failed");
            zs.next_in = const_cast<Bytef*>(comp.data());
            zs.avail_in = uInt(comp.size());
            const size_t kChunk = size_t(1) << 22;
            uint64_t got = 0;
            int rc = Z_OK;
            while (got < bytes && rc == Z_OK) {
                const size_t step = size_t(std::min<uint64_t>(kChunk, bytes - got));
                raw.resize(size_t(got) + step);
                zs.next_out = raw.data() + got;
                zs.avail_out = uInt(step);
                rc = inflate(&zs, Z_NO_FLUSH);
                got = zs.total_out;
            }
            inflateEnd(&zs);
            if (rc != Z_OK && rc != Z_STREAM_END) throw FormatError(path + ": corrupt gzip data");
            if (got < bytes)
                throw FormatError(path + ": the NRRD header claims " + std::to_string(bytes) + " bytes of data, the gzip stream holds " +
                                  std::to_string(got));
            raw.resize(size_t(bytes));
        } else {
            raw = gunzip(dataPath, bytes);
        }
    } else {
        throw FormatError(path + ": unsupported NRRD encoding '" + enc + "' (raw and gzip are supported)");
    }
    DenseVolume v;
    if (dataPath != path) v.dataPath = dataPath;
    v.dims = dims;
    v.values.resize(size_t(n));
    decode(raw.data(), size_t(n), type, big, 1.0, 0.0, v.values.data());
    v.indexToWorld = M;
    return v;
}

DenseVolume readNifti(const std::string& path)
{
    const bool gz = path.size() > 3 && lower(path.substr(path.size() - 3)) == ".gz";
    // Header first (348 bytes), from the raw or the inflated stream.
    std::vector<uint8_t> hdr;
    if (gz) hdr = gunzip(path, 348);
    else {
        if (fileSize(path) < 348) throw FormatError(path + ": too short for a NIfTI-1 header");
        hdr = readRange(path, 0, 348);
    }
    int32_t sizeof_hdr;
    std::memcpy(&sizeof_hdr, hdr.data(), 4);
    bool swap = false;
    if (sizeof_hdr != 348) {
        uint8_t b[4] = {hdr[3], hdr[2], hdr[1], hdr[0]};
        std::memcpy(&sizeof_hdr, b, 4);
        if (sizeof_hdr != 348) throw FormatError(path + ": not a NIfTI-1 file (sizeof_hdr is not 348)");
        swap = true;
    }
    auto rd = [&](size_t off, size_t n, void* out) {
        uint8_t b[8];
        for (size_t k = 0; k < n; ++k) b[k] = hdr[off + (swap ? n - 1 - k : k)];
        std::memcpy(out, b, n);
    };
    auto i16 = [&](size_t off) { int16_t v; rd(off, 2, &v); return v; };
    auto f32 = [&](size_t off) { float v; rd(off, 4, &v); return double(v); };
    const char* magic = reinterpret_cast<const char*>(hdr.data() + 344);
    if (std::memcmp(magic, "n+1", 4) != 0 && std::memcmp(magic, "ni1", 4) != 0)
        throw FormatError(path + ": bad NIfTI-1 magic");
    if (std::memcmp(magic, "ni1", 4) == 0) throw FormatError(path + ": two-file NIfTI (.hdr/.img) is not supported");
    const int16_t ndim = i16(40);
    if (ndim < 3 || ndim > 7) throw FormatError(path + ": NIfTI dim[0] = " + std::to_string(ndim) + " (expected 3 to 7)");
    std::array<int64_t, 3> dims{{i16(42), i16(44), i16(46)}};
    for (int k = 4; k <= ndim; ++k)
        if (i16(size_t(40 + 2 * k)) > 1) throw FormatError(path + ": only 3-D scalar NIfTI volumes are supported");
    const int16_t dtype = i16(70);
    SampleType type;
    switch (dtype) {
    case 2: type = SampleType::UInt8; break;
    case 4: type = SampleType::Int16; break;
    case 8: type = SampleType::Int32; break;
    case 16: type = SampleType::Float32; break;
    case 64: type = SampleType::Float64; break;
    case 256: type = SampleType::Int8; break;
    case 512: type = SampleType::UInt16; break;
    case 768: type = SampleType::UInt32; break;
    default: throw FormatError(path + ": unsupported NIfTI datatype " + std::to_string(dtype));
    }
    const int64_t n = checkedVoxels(dims, path);
    const double voxOffset = f32(108);
    if (!(voxOffset >= 348.0) || voxOffset > 1e9) throw FormatError(path + ": bad NIfTI vox_offset");
    double slope = f32(112), inter = f32(116);
    if (!(slope != 0.0) || !std::isfinite(slope)) { slope = 1.0; inter = 0.0; }
    if (!std::isfinite(inter)) inter = 0.0;
    const uint64_t off = uint64_t(voxOffset), bytes = uint64_t(n) * sampleBytes(type);
    std::vector<uint8_t> data;
    if (gz) {
        std::vector<uint8_t> all = gunzip(path, off + bytes);
        data.assign(all.begin() + ptrdiff_t(off), all.end());
    } else {
        const uint64_t have = fileSize(path);
        if (have < off + bytes)
            throw FormatError(path + ": the header claims " + std::to_string(bytes) + " bytes of data, the file holds " +
                              std::to_string(have > off ? have - off : 0));
        data = readRange(path, off, bytes);
    }
    DenseVolume v;
    v.dims = dims;
    v.values.resize(size_t(n));
    const bool dataBig = swap != hostBigEndian();
    decode(data.data(), size_t(n), type, dataBig, slope, inter, v.values.data());

    // Geometry: sform if set, else qform, else pixdim scaling. NIfTI maps column vectors
    // (x y z) = A (i j k) + t; OpenVDB uses rows: M = A^T with t in the last row.
    openvdb::math::Mat4d M = openvdb::math::Mat4d::identity();
    const int16_t qcode = i16(252), scode = i16(254);
    const double pd[4] = {f32(76), f32(80), f32(84), f32(88)};
    if (scode > 0) {
        for (int r = 0; r < 3; ++r) {
            for (int c = 0; c < 3; ++c) M(c, r) = f32(size_t(280 + 16 * r + 4 * c));
            M(3, r) = f32(size_t(280 + 16 * r + 12));
        }
    } else if (qcode > 0) {
        const double b = f32(256), c = f32(260), d = f32(264);
        const double a = std::sqrt(std::max(0.0, 1.0 - (b * b + c * c + d * d)));
        const double qfac = pd[0] < 0 ? -1.0 : 1.0;
        const double R[3][3] = {{a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)},
                                {2 * (b * c + a * d), a * a + c * c - b * b - d * d, 2 * (c * d - a * b)},
                                {2 * (b * d - a * c), 2 * (c * d + a * b), a * a + d * d - c * c - b * b}};
        const double s[3] = {std::abs(pd[1]), std::abs(pd[2]), std::abs(pd[3]) * qfac};
        for (int r = 0; r < 3; ++r)
            for (int cc = 0; cc < 3; ++cc) M(cc, r) = R[r][cc] * (s[cc] > 0 || s[cc] < 0 ? s[cc] : 1.0);
        M(3, 0) = f32(268);
        M(3, 1) = f32(272);
        M(3, 2) = f32(276);
    } else {
        for (int a = 0; a < 3; ++a) M(a, a) = pd[a + 1] > 0 ? pd[a + 1] : 1.0;
    }
    if (std::abs(M.getMat3().det()) < 1e-300) throw FormatError(path + ": NIfTI geometry is singular");
    v.indexToWorld = M;
    return v;
}

DenseVolume readVolume(const std::string& path, const RawSpec* raw)
{
    const std::string l = lower(path);
    auto ends = [&](const char* e) { return l.size() >= std::strlen(e) && l.compare(l.size() - std::strlen(e), std::string::npos, e) == 0; };
    if (raw) return readRaw(path, *raw);
    if (ends(".nrrd") || ends(".nhdr")) return readNrrd(path);
    if (ends(".nii") || ends(".nii.gz")) return readNifti(path);
    if (ends(".raw")) throw ValueError(path + ": a raw file needs --dims and --type");
    throw ValueError(path + ": unsupported volume format (expected .raw, .nrrd, .nhdr, .nii or .nii.gz)");
}

} // namespace io
} // namespace tsvdb
