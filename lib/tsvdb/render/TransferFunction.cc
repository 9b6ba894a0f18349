// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/TransferFunction.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parse.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <sstream>

namespace tsvdb {
namespace render {

namespace {

using util::parseNumber;

std::vector<std::string> split(const std::string& s, char sep)
{
    std::vector<std::string> out;
    std::string cur;
    std::istringstream is(s);
    while (std::getline(is, cur, sep)) out.push_back(cur);
    if (!s.empty() && s.back() == sep) out.emplace_back();
    return out;
}

} // namespace

TransferFunction::TransferFunction(std::vector<Point> points) : mPoints(std::move(points))
{
    if (mPoints.empty()) throw ValueError("transfer function: no points");
    for (size_t i = 0; i < mPoints.size(); ++i) {
        if (!std::isfinite(mPoints[i].value))
            throw ValueError("transfer function: point " + std::to_string(i + 1) + " has a non-finite value");
        if (i > 0 && !(mPoints[i].value > mPoints[i - 1].value))
            throw ValueError("transfer function: values must increase (point " + std::to_string(i + 1) + ")");
        for (double c : mPoints[i].rgba)
            if (!(c >= 0.0 && c <= 1.0))
                throw ValueError("transfer function: colour and opacity must lie in [0, 1] (point " +
                                 std::to_string(i + 1) + ")");
    }
}

TransferFunction TransferFunction::parse(const std::string& spec)
{
    const std::string what = "transfer function '" + spec + "'";
    if (spec.rfind("ramp:", 0) == 0) {
        const auto f = split(spec.substr(5), ':');
        if (f.size() != 2) throw ValueError(what + ": expected ramp:LO:HI");
        const double lo = parseNumber(f[0], what), hi = parseNumber(f[1], what);
        if (!(hi > lo)) throw ValueError(what + ": expected LO < HI");
        return TransferFunction({{lo, {0, 0, 0, 0}}, {hi, {1, 1, 1, 1}}});
    }
    std::vector<Point> pts;
    for (const std::string& item : split(spec, ';')) {
        const size_t colon = item.find(':');
        if (colon == std::string::npos) throw ValueError(what + ": expected V:R,G,B,A, got '" + item + "'");
        Point p;
        p.value = parseNumber(item.substr(0, colon), what);
        const auto c = split(item.substr(colon + 1), ',');
        if (c.size() != 4) throw ValueError(what + ": expected 4 components R,G,B,A in '" + item + "'");
        for (int k = 0; k < 4; ++k) p.rgba[size_t(k)] = parseNumber(c[size_t(k)], what);
        pts.push_back(p);
    }
    try {
        return TransferFunction(std::move(pts));
    } catch (const ValueError& e) {
        throw ValueError(what + ": " + std::string(e.what()).substr(std::string("transfer function: ").size()));
    }
}

TransferFunction TransferFunction::readTable(const std::string& path)
{
    std::ifstream in(path);
    if (!in) throw IoError(path + ": cannot open transfer function table");
    std::vector<Point> pts;
    std::string line;
    int lineNo = 0;
    while (std::getline(in, line)) {
        ++lineNo;
        const size_t hash = line.find('#');
        if (hash != std::string::npos) line.resize(hash);
        std::istringstream is(line);
        std::vector<std::string> f;
        std::string tok;
        while (is >> tok) f.push_back(tok);
        if (f.empty()) continue;
        const std::string what = path + ":" + std::to_string(lineNo);
        if (f.size() != 5) throw ValueError(what + ": expected 'V R G B A'");
        Point p;
        p.value = parseNumber(f[0], what);
        for (int k = 0; k < 4; ++k) p.rgba[size_t(k)] = parseNumber(f[size_t(k) + 1], what);
        pts.push_back(p);
    }
    try {
        return TransferFunction(std::move(pts));
    } catch (const ValueError& e) {
        throw ValueError(path + ": " + e.what());
    }
}

TransferFunction::RGBA TransferFunction::operator()(double v, double* dOpacity) const
{
    if (dOpacity) *dOpacity = 0.0;
    if (mPoints.empty()) return {0, 0, 0, 0};
    if (!(v > mPoints.front().value)) return mPoints.front().rgba;
    if (v >= mPoints.back().value) return mPoints.back().rgba;
    const auto it = std::upper_bound(mPoints.begin(), mPoints.end(), v,
                                     [](double x, const Point& p) { return x < p.value; });
    const Point& b = *it;
    const Point& a = *(it - 1);
    const double w = (v - a.value) / (b.value - a.value);
    RGBA out;
    for (size_t k = 0; k < 4; ++k) out[k] = a.rgba[k] + w * (b.rgba[k] - a.rgba[k]);
    if (dOpacity) *dOpacity = (b.rgba[3] - a.rgba[3]) / (b.value - a.value);
    return out;
}

double TransferFunction::maxOpacity(double lo, double hi) const
{
    if (mPoints.empty()) return 0.0;
    double m = std::max((*this)(lo)[3], (*this)(hi)[3]);
    for (const Point& p : mPoints)
        if (p.value > lo && p.value < hi) m = std::max(m, p.rgba[3]);
    return m;
}

} // namespace render
} // namespace tsvdb
