// SPDX-License-Identifier: Apache-2.0
/// @file TransferFunction.h
/// @brief Classification of a scalar attribute into colour and opacity (METHOD.md 8): a
/// piecewise-linear map from value to (r, g, b, opacity), clamped at both ends.
///
/// Opacity is per voxel of path length (like the opacity attribute of emission-absorption
/// models), so it is step-size independent: the renderer turns it into extinction
/// -ln(1 - opacity).
#pragma once

#include <array>
#include <string>
#include <vector>

namespace tsvdb {
namespace render {

class TransferFunction {
public:
    using RGBA = std::array<double, 4>;
    struct Point {
        double value;
        RGBA rgba;
    };

    TransferFunction() = default;
    /// @throw ValueError unless there is at least one point, values increase strictly and
    /// every component lies in [0, 1].
    explicit TransferFunction(std::vector<Point> points);

    /// Parse "V:R,G,B,A;V:R,G,B,A;..." (at least one point), or "ramp:LO:HI" (black and clear
    /// at LO to white and opaque at HI). @throw ValueError naming the problem.
    static TransferFunction parse(const std::string& spec);
    /// Read a table file: one "V R G B A" point per line, '#' starts a comment.
    /// @throw IoError / ValueError naming the file and line.
    static TransferFunction readTable(const std::string& path);

    bool empty() const { return mPoints.empty(); }
    const std::vector<Point>& points() const { return mPoints; }
    /// Colour and opacity at @a v, and d(opacity)/dv (for Newton on the opacity).
    RGBA operator()(double v, double* dOpacity = nullptr) const;
    /// Largest opacity over values in [lo, hi] (for empty-space skipping).
    double maxOpacity(double lo, double hi) const;

private:
    std::vector<Point> mPoints;
};

} // namespace render
} // namespace tsvdb
