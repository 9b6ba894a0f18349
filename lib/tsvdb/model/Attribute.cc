// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/Attribute.h>

#include <tsvdb/Exception.h>

#include <cmath>

namespace tsvdb {
namespace model {

const char* typeName(AttributeType t)
{
    switch (t) {
    case AttributeType::Float: return "float";
    case AttributeType::Vec3: return "vec3";
    }
    return "unknown";
}

void Attribute::checkHeader() const
{
    if (mName.empty()) throw ValueError("attribute name is empty");
    if (int(mBackground.size()) != channels())
        throw ValueError("attribute '" + mName + "': background has " +
                         std::to_string(mBackground.size()) + " channels, expected " +
                         std::to_string(channels()));
}

Attribute::Attribute(std::string name, AttributeType type, lattice::TLattice lat,
                     std::vector<double> background, Precision precision)
    : mName(std::move(name)), mType(type), mPrecision(precision), mBackground(std::move(background))
{
    checkHeader();
    lat.build();
    std::vector<double> values(lat.anchorCount() * size_t(channels()));
    for (size_t a = 0; a < lat.anchorCount(); ++a)
        for (int c = 0; c < channels(); ++c) values[a * size_t(channels()) + size_t(c)] = mBackground[size_t(c)];
    setLattice(std::move(lat), std::move(values));
}

Attribute::Attribute(std::string name, AttributeType type, lattice::TLattice lat,
                     std::vector<double> background, std::vector<double> controlValues,
                     Precision precision, bool threaded, Extraction extraction, double quantisationStep)
    : mName(std::move(name)), mType(type), mPrecision(precision), mExtraction(extraction),
      mBackground(std::move(background))
{
    checkHeader();
    setLattice(std::move(lat), std::move(controlValues), threaded);
    if (quantisationStep != 0.0) {
        mQuantStep = quantisationStep;
        quantisedValues(); // checks that the values are on the step's grid
    }
}

void Attribute::checkHasControl(const char* what) const
{
    if (mEvaluationOnly)
        throw ValueError("attribute '" + mName + "' was made for evaluation only (no control values): cannot " + what);
}

Attribute Attribute::evaluationOnly(std::string name, AttributeType type, const lattice::LeafLocator& locator,
                                    std::vector<uint64_t> anchorKeys, const lattice::Coord& origin,
                                    int32_t rootSize, const lattice::Coord& rootCounts,
                                    std::vector<double> background, std::vector<double> controlValues,
                                    Precision precision, double quantisationStep, bool threaded)
{
    Attribute a;
    a.mName = std::move(name);
    a.mType = type;
    a.mPrecision = precision;
    a.mExtraction = Extraction::Bricks;
    a.mBackground = std::move(background);
    a.checkHeader();
    a.mLattice = std::make_shared<const lattice::TLattice>(origin, rootSize, rootCounts);
    a.roundValues(controlValues, anchorKeys.size());
    if (quantisationStep != 0.0) {
        // Every value on the step's grid (as quantisedValues() checks for a full attribute).
        const size_t nc = size_t(a.channels());
        for (size_t i = 0; i < controlValues.size(); ++i) {
            const double q = std::nearbyint((controlValues[i] - a.mBackground[i % nc]) / quantisationStep);
            double back = a.mBackground[i % nc] + q * quantisationStep;
            if (precision == Precision::Float32) back = double(float(back));
            if (back != controlValues[i])
                throw ValueError("attribute '" + a.mName + "': control value " + std::to_string(controlValues[i]) +
                                 " is not quantised with step " + std::to_string(quantisationStep));
        }
    }
    auto bricks = std::make_shared<BrickField>();
    bricks->buildLazy(locator, std::move(anchorKeys), a.mLattice->domain(), rootSize, std::move(controlValues),
                      a.channels(), threaded);
    a.mBricks = std::move(bricks);
    a.mQuantStep = quantisationStep;
    a.mEvaluationOnly = true;
    return a;
}

void Attribute::roundValues(std::vector<double>& values, size_t anchors) const
{
    if (values.size() != anchors * size_t(channels()))
        throw ValueError("attribute '" + mName + "': " + std::to_string(values.size()) +
                         " control values for " + std::to_string(anchors) +
                         " anchors x " + std::to_string(channels()) + " channels");
    for (double& v : values) {
        if (mPrecision == Precision::Float32 && std::isfinite(v)) v = double(float(v));
        if (!std::isfinite(v))
            throw ValueError("attribute '" + mName + "': control value is not finite" +
                             (mPrecision == Precision::Float32 ? " in float precision" : ""));
    }
}

namespace {
/// |k| bound of quantised values: exact in double.
constexpr double kMaxQuantised = 4503599627370496.0; // 2^52
} // namespace

void Attribute::quantise(double step, bool threaded)
{
    checkHasControl("quantise it");
    if (!(step > 0.0) || !std::isfinite(step))
        throw ValueError("attribute '" + mName + "': quantisation step must be positive and finite");
    std::vector<double> values(mControl.size());
    const size_t nc = size_t(channels());
    for (size_t i = 0; i < values.size(); ++i) {
        const double k = std::nearbyint((mControl[i] - mBackground[i % nc]) / step);
        if (!(std::abs(k) <= kMaxQuantised))
            throw ValueError("attribute '" + mName + "': quantisation step " + std::to_string(step) +
                             " is too small for control value " + std::to_string(mControl[i]));
        values[i] = mBackground[i % nc] + k * step;
    }
    setControlValues(std::move(values), threaded);
    mQuantStep = step;
}

std::vector<int64_t> Attribute::quantisedValues() const
{
    checkHasControl("give its quantised values");
    if (mQuantStep <= 0.0) throw LookupError("attribute '" + mName + "' is not quantised");
    const size_t nc = size_t(channels());
    std::vector<int64_t> k(mControl.size());
    for (size_t i = 0; i < k.size(); ++i) {
        const double q = std::nearbyint((mControl[i] - mBackground[i % nc]) / mQuantStep);
        double back = mBackground[i % nc] + q * mQuantStep;
        if (mPrecision == Precision::Float32) back = double(float(back));
        if (!(std::abs(q) <= kMaxQuantised) || back != mControl[i])
            throw ValueError("attribute '" + mName + "': control value " + std::to_string(mControl[i]) +
                             " is not quantised with step " + std::to_string(mQuantStep));
        k[i] = int64_t(q);
    }
    return k;
}

void Attribute::setControlValues(std::vector<double> values, bool threaded)
{
    checkHasControl("set its control values (give it a lattice with setLattice)");
    roundValues(values, mLattice->anchorCount());
    mControl = std::move(values);
    mQuantStep = 0.0; // new values: quantise() marks them again
    mBricks.reset();
    if (mExtraction == Extraction::Bricks) {
        mField = BezierField();
        auto bricks = std::make_shared<BrickField>();
        bricks->build(*mLattice, mControl.data(), channels(), threaded);
        mBricks = std::move(bricks);
    } else if (mExtraction == Extraction::Lazy) {
        mField.buildLazy(mLattice, mControl.data(), channels(), mPrecision == Precision::Float64);
    } else {
        mField.build(*mLattice, mControl.data(), channels(), mPrecision == Precision::Float64, threaded);
    }
}

void Attribute::setLattice(lattice::TLattice lat, std::vector<double> values, bool threaded)
{
    // Lazy extraction filters cell anchors; bricks read the roots' anchor lists.
    lat.build(/*elementAnchors=*/mExtraction == Extraction::Eager);
    mLattice = std::make_shared<const lattice::TLattice>(std::move(lat));
    mEvaluationOnly = false;
    setControlValues(std::move(values), threaded);
}

} // namespace model
} // namespace tsvdb
