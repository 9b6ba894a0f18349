// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/ImageIo.h>

#include <tsvdb/Exception.h>
#include <tsvdb/io/TsFile.h>

#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfInputFile.h>
#include <ImfOutputFile.h>
#include <ImfStringAttribute.h>
#include <ImfThreading.h>
#include <ImathBox.h>
#include <half.h>

#include <png.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <memory>
#include <thread>

namespace tsvdb {
namespace render {

double linearToSrgb(double v)
{
    v = std::min(std::max(v, 0.0), 1.0);
    return v <= 0.0031308 ? 12.92 * v : 1.055 * std::pow(v, 1.0 / 2.4) - 0.055;
}

bool isSupportedImagePath(const std::string& path, std::string* ext)
{
    const size_t dot = path.find_last_of('.');
    if (dot == std::string::npos || path.find('/', dot) != std::string::npos) return false;
    std::string e = path.substr(dot + 1);
    std::transform(e.begin(), e.end(), e.begin(), [](unsigned char c) { return char(std::tolower(c)); });
    if (ext) *ext = e;
    return e == "exr" || e == "png" || e == "ppm";
}

void writeExr(const std::string& path, const Image& img, const ExrOptions& opts)
{
    const PixelWindow& w = img.window;
    const Imath::Box2i display(Imath::V2i(0, 0), Imath::V2i(img.fullWidth - 1, img.fullHeight - 1));
    const Imath::Box2i data(Imath::V2i(w.x0, w.y0), Imath::V2i(w.x1, w.y1));
    Imf::Header header(display, data);
    switch (opts.compression) {
    case ExrCompression::None: header.compression() = Imf::NO_COMPRESSION; break;
    case ExrCompression::Rle: header.compression() = Imf::RLE_COMPRESSION; break;
    case ExrCompression::Zip: // zlib level 1: within 0.5% of the default level's size, about half its time
        header.compression() = Imf::ZIP_COMPRESSION;
        header.zipCompressionLevel() = 1;
        break;
    }
    for (const auto& kv : opts.attributes) header.insert(kv.first, Imf::StringAttribute(kv.second));
    const Imf::PixelType ct = opts.half ? Imf::HALF : Imf::FLOAT;
    for (const char* c : {"R", "G", "B", "A"}) header.channels().insert(c, Imf::Channel(ct));
    if (opts.writeDepth) header.channels().insert("Z", Imf::Channel(Imf::FLOAT));
    const bool aovs = opts.writeAovs && !img.samples.empty();
    if (aovs) {
        header.channels().insert("samples", Imf::Channel(Imf::FLOAT));
        header.channels().insert("transmittance", Imf::Channel(Imf::FLOAT));
        if (!img.normal.empty())
            for (const char* n : {"N.x", "N.y", "N.z"}) header.channels().insert(n, Imf::Channel(Imf::FLOAT));
    }
    const size_t W = size_t(img.width()), H = size_t(img.height());
    std::vector<half> hbuf;
    if (opts.half) {
        hbuf.resize(img.rgba.size());
        for (size_t i = 0; i < img.rgba.size(); ++i) hbuf[i] = half(img.rgba[i]);
    }
    // Slices are addressed with the data window's origin: base = ptr - (x0 + y0 * W) * stride.
    const ptrdiff_t origin = ptrdiff_t(w.x0) + ptrdiff_t(w.y0) * ptrdiff_t(W);
    Imf::FrameBuffer fb;
    const char* names[4] = {"R", "G", "B", "A"};
    for (int c = 0; c < 4; ++c) {
        if (opts.half) {
            char* base = reinterpret_cast<char*>(hbuf.data() + c) - origin * ptrdiff_t(4 * sizeof(half));
            fb.insert(names[c], Imf::Slice(Imf::HALF, base, 4 * sizeof(half), 4 * sizeof(half) * W));
        } else {
            char* base = reinterpret_cast<char*>(const_cast<float*>(img.rgba.data()) + c) -
                         origin * ptrdiff_t(4 * sizeof(float));
            fb.insert(names[c], Imf::Slice(Imf::FLOAT, base, 4 * sizeof(float), 4 * sizeof(float) * W));
        }
    }
    auto plane = [&](const char* name, const std::vector<float>& v) {
        char* base = reinterpret_cast<char*>(const_cast<float*>(v.data())) - origin * ptrdiff_t(sizeof(float));
        fb.insert(name, Imf::Slice(Imf::FLOAT, base, sizeof(float), sizeof(float) * W));
    };
    if (opts.writeDepth) plane("Z", img.depth);
    if (aovs) {
        plane("samples", img.samples);
        plane("transmittance", img.transmittance);
        if (!img.normal.empty()) { // interleaved x, y, z
            const char* names3[3] = {"N.x", "N.y", "N.z"};
            for (int c = 0; c < 3; ++c) {
                char* base = reinterpret_cast<char*>(const_cast<float*>(img.normal.data()) + c) -
                             origin * ptrdiff_t(3 * sizeof(float));
                fb.insert(names3[c], Imf::Slice(Imf::FLOAT, base, 3 * sizeof(float), 3 * sizeof(float) * W));
            }
        }
    }
    // Compress scanline blocks on all cores (as vdb_render does); the file does not depend
    // on the thread count.
    const int threads = opts.threads > 0 ? opts.threads : int(std::max(1u, std::thread::hardware_concurrency()));
    Imf::setGlobalThreadCount(threads > 1 ? threads : 0);
    io::writeAtomicVia(path, [&](const std::string& tmp) {
        try {
            Imf::OutputFile file(tmp.c_str(), header);
            file.setFrameBuffer(fb);
            file.writePixels(int(H));
        } catch (const std::exception& e) {
            throw IoError(path + ": cannot write EXR: " + e.what());
        }
    });
}

Image readExr(const std::string& path)
{
    try {
        Imf::InputFile file(path.c_str());
        const Imath::Box2i dw = file.header().dataWindow(), disp = file.header().displayWindow();
        Image img;
        img.fullWidth = disp.max.x - disp.min.x + 1;
        img.fullHeight = disp.max.y - disp.min.y + 1;
        img.window = {dw.min.x, dw.max.x, dw.min.y, dw.max.y};
        const size_t W = size_t(img.width()), H = size_t(img.height());
        img.rgba.assign(W * H * 4, 0.0f);
        img.depth.assign(W * H, 0.0f);
        const ptrdiff_t origin = ptrdiff_t(dw.min.x) + ptrdiff_t(dw.min.y) * ptrdiff_t(W);
        Imf::FrameBuffer fb;
        const char* names[4] = {"R", "G", "B", "A"};
        for (int c = 0; c < 4; ++c) {
            char* base = reinterpret_cast<char*>(img.rgba.data() + c) - origin * ptrdiff_t(4 * sizeof(float));
            fb.insert(names[c], Imf::Slice(Imf::FLOAT, base, 4 * sizeof(float), 4 * sizeof(float) * W));
        }
        char* zb = reinterpret_cast<char*>(img.depth.data()) - origin * ptrdiff_t(sizeof(float));
        fb.insert("Z", Imf::Slice(Imf::FLOAT, zb, sizeof(float), sizeof(float) * W, 1, 1,
                                  std::numeric_limits<float>::infinity()));
        file.setFrameBuffer(fb);
        file.readPixels(dw.min.y, dw.max.y);
        return img;
    } catch (const std::exception& e) {
        throw IoError(path + ": cannot read EXR: " + e.what());
    }
}

namespace {

std::vector<uint8_t> srgb8(const Image& img)
{
    if (img.window.x0 != 0 || img.window.y0 != 0 || img.width() != img.fullWidth ||
        img.height() != img.fullHeight)
        throw ValueError("PNG and PPM previews need the full frame (no --crop)");
    const size_t n = size_t(img.width()) * size_t(img.height());
    std::vector<uint8_t> out(n * 3);
    for (size_t i = 0; i < n; ++i)
        for (int c = 0; c < 3; ++c)
            out[i * 3 + size_t(c)] = uint8_t(std::lround(255.0 * linearToSrgb(img.rgba[i * 4 + size_t(c)])));
    return out;
}

} // namespace

void writePpm(const std::string& path, const Image& img)
{
    const std::vector<uint8_t> px = srgb8(img);
    std::string head = "P6\n" + std::to_string(img.width()) + " " + std::to_string(img.height()) + "\n255\n";
    std::vector<uint8_t> bytes(head.begin(), head.end());
    bytes.insert(bytes.end(), px.begin(), px.end());
    io::writeFileAtomic(path, bytes.data(), bytes.size());
}

void writePng(const std::string& path, const Image& img)
{
    const std::vector<uint8_t> px = srgb8(img);
    io::writeAtomicVia(path, [&](const std::string& tmp) {
        FILE* fp = std::fopen(tmp.c_str(), "wb");
        if (!fp) throw IoError(path + ": cannot open for writing");
        png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
        png_infop info = png ? png_create_info_struct(png) : nullptr;
        if (!png || !info) {
            png_destroy_write_struct(&png, &info);
            std::fclose(fp);
            throw IoError(path + ": cannot initialise libpng");
        }
        std::vector<png_bytep> rows(size_t(img.height()));
        for (size_t r = 0; r < rows.size(); ++r)
            rows[r] = const_cast<png_bytep>(px.data() + r * size_t(img.width()) * 3);
        if (setjmp(png_jmpbuf(png))) {
            png_destroy_write_struct(&png, &info);
            std::fclose(fp);
            throw IoError(path + ": cannot write PNG");
        }
        png_init_io(png, fp);
        png_set_IHDR(png, info, png_uint_32(img.width()), png_uint_32(img.height()), 8, PNG_COLOR_TYPE_RGB,
                     PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
        png_set_sRGB(png, info, PNG_sRGB_INTENT_PERCEPTUAL);
        png_write_info(png, info);
        png_write_image(png, rows.data());
        png_write_end(png, nullptr);
        png_destroy_write_struct(&png, &info);
        const bool bad = std::ferror(fp) != 0;
        if (std::fclose(fp) != 0 || bad) throw IoError(path + ": write failed");
    });
}

void writeImage(const std::string& path, const Image& img, const ExrOptions& exr)
{
    std::string ext;
    if (!isSupportedImagePath(path, &ext))
        throw ValueError(path + ": unsupported image format (expected .exr, .png or .ppm)");
    if (ext == "exr") writeExr(path, img, exr);
    else if (ext == "png") writePng(path, img);
    else writePpm(path, img);
}

} // namespace render
} // namespace tsvdb
