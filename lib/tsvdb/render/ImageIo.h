// SPDX-License-Identifier: Apache-2.0
/// @file ImageIo.h
/// @brief Writing rendered images: OpenEXR (premultiplied RGBA, Z, AOVs, data window inside
/// the display window, string header attributes) and 8-bit sRGB PNG / PPM previews. Every
/// writer goes through a temporary file renamed into place: no half-written output.
#pragma once

#include <tsvdb/render/Renderer.h>

#include <string>
#include <utility>
#include <vector>

namespace tsvdb {
namespace render {

enum class ExrCompression { None, Rle, Zip };

struct ExrOptions {
    ExrCompression compression = ExrCompression::Zip; ///< vdb_render's default
    bool half = false;      ///< RGBA as half floats (Z and AOVs stay float)
    bool writeDepth = true; ///< a Z channel
    bool writeAovs = false; ///< "samples", "transmittance" and (Surface shading) "N.x/y/z" channels, when the image has them
    int threads = 0;        ///< compression threads (0 = all cores, 1 = none)
    /// String attributes for the header (e.g. the command line, the model checksum).
    std::vector<std::pair<std::string, std::string>> attributes;
};

/// @throw IoError naming the file.
void writeExr(const std::string& path, const Image& img, const ExrOptions& opts);
/// 8-bit sRGB-encoded RGB of the premultiplied colour (i.e. over black). The image must cover
/// the full frame. @throw IoError / ValueError.
void writePng(const std::string& path, const Image& img);
void writePpm(const std::string& path, const Image& img);

/// Write by extension (.exr, .png, .ppm; case-insensitive). @throw ValueError for another.
void writeImage(const std::string& path, const Image& img, const ExrOptions& exr);
/// Whether @a path has an extension writeImage understands.
bool isSupportedImagePath(const std::string& path, std::string* ext = nullptr);

/// Read the RGBA (and Z if present) of an EXR written by writeExr, for tests and tools.
/// @throw IoError.
Image readExr(const std::string& path);

/// The sRGB transfer function (linear [0, 1] -> encoded [0, 1]).
double linearToSrgb(double v);

} // namespace render
} // namespace tsvdb
