// SPDX-License-Identifier: Apache-2.0
/// @file Attribute.h
/// @brief One attribute of a heterogeneous model: a scalar or 3-vector T-spline field with a
/// name, its own T-lattice, control values and background.
#pragma once

#include <tsvdb/lattice/TLattice.h>
#include <tsvdb/model/BezierField.h>
#include <tsvdb/model/BrickField.h>
#include <tsvdb/model/FitStats.h>

#include <memory>
#include <string>
#include <vector>

namespace tsvdb {
namespace model {

enum class AttributeType : uint8_t {
    Float = 0, ///< one channel (from a FloatGrid or DoubleGrid)
    Vec3 = 1,  ///< three channels sharing one lattice (colour, from a Vec3SGrid)
};

/// Precision with which control values are stored in .ts files. Control values are rounded
/// to it when set, so a model in memory is exactly what a file holds. The Bezier coefficients
/// used for evaluation are kept in the same precision (float: half the memory and faster,
/// relative error near 1e-7; double: exact to rounding).
enum class Precision : uint8_t { Float32 = 0, Float64 = 1 };

inline int channelCount(AttributeType t) { return t == AttributeType::Vec3 ? 3 : 1; }
const char* typeName(AttributeType t);

class Attribute {
public:
    /// @param lattice    T-lattice of this attribute (built here if it is not yet)
    /// @param background value outside the active region, per channel (size = channels)
    /// The control values start at the background, i.e. the attribute is constant.
    Attribute(std::string name, AttributeType type, lattice::TLattice lattice,
              std::vector<double> background, Precision precision = Precision::Float32);
    /// Same with the control values given (anchor-major): the evaluation structures are
    /// built once. @throw ValueError as setControlValues.
    /// @a extraction: when the evaluation structures compute their Bezier coefficients (see
    /// BezierField; later setControlValues / setLattice calls keep the choice).
    /// @a quantisationStep > 0: the values are quantised with that step (see quantise());
    /// @throw ValueError if they are not.
    Attribute(std::string name, AttributeType type, lattice::TLattice lattice,
              std::vector<double> background, std::vector<double> controlValues,
              Precision precision = Precision::Float32, bool threaded = true,
              Extraction extraction = Extraction::Eager, double quantisationStep = 0.0);

    /// An attribute for evaluation only, made straight into bricks (Extraction::Bricks) from
    /// what they need of a lattice (see model::BrickField::build): a leaf locator of it, its
    /// anchor keys and its domain (origin, root size and root counts); the lattice itself may
    /// be gone when the locator does not need it (io::readModel with
    /// ReadOptions::evaluationOnly frees its octree before decoding the values). Control values
    /// as the other constructor takes them (rounded to @a precision, on the grid of
    /// @a quantisationStep when it is > 0). The attribute holds only its bricks, each summed
    /// on its first evaluation (BrickField::buildLazy, which keeps the keys and values for
    /// that), so it reads fast and evaluates and renders in the least memory for the part
    /// that is evaluated; but it has no control values (controlValues()), its lattice()
    /// is the unrefined domain, and it cannot be written, quantised or given new values
    /// (setLattice makes it a full attribute again).
    /// @throw ValueError as the other constructors.
    static Attribute evaluationOnly(std::string name, AttributeType type, const lattice::LeafLocator& locator,
                                    std::vector<uint64_t> anchorKeys, const lattice::Coord& origin,
                                    int32_t rootSize, const lattice::Coord& rootCounts,
                                    std::vector<double> background, std::vector<double> controlValues,
                                    Precision precision = Precision::Float32, double quantisationStep = 0.0,
                                    bool threaded = true);
    /// Whether this attribute was made with evaluationOnly().
    bool isEvaluationOnly() const { return mEvaluationOnly; }

    const std::string& name() const { return mName; }
    AttributeType type() const { return mType; }
    int channels() const { return channelCount(mType); }
    Precision precision() const { return mPrecision; }
    const lattice::TLattice& lattice() const { return *mLattice; }
    std::shared_ptr<const lattice::TLattice> latticePtr() const { return mLattice; }
    const std::vector<double>& background() const { return mBackground; }

    /// Control values, anchor-major: controlValues()[a * channels() + c] (empty when
    /// isEvaluationOnly()).
    const std::vector<double>& controlValues() const { return mControl; }
    /// Replace the control values (size anchors x channels), rounding to precision(), and
    /// rebuild the Bezier extraction. @throw ValueError on a size mismatch or non-finite value.
    void setControlValues(std::vector<double> values, bool threaded = true);
    /// Replace lattice and control values together (after refinement).
    void setLattice(lattice::TLattice lattice, std::vector<double> values, bool threaded = true);

    /// @name Quantisation (compact storage, see io/ControlCoding.h)
    /// Quantised control values are background[c] + k * step for integers k (then rounded to
    /// precision()); each moved by at most step / 2, and so the field, whose basis is a
    /// non-negative partition of unity, by at most step / 2 (plus the precision's rounding).
    /// @{
    /// The step in value units; 0 when the values are not quantised (stored losslessly).
    double quantisationStep() const { return mQuantStep; }
    /// Round every control value to the nearest background[c] + k * @a step and rebuild the
    /// evaluation structures. @throw ValueError for a step that is not positive and finite, or
    /// so small that some k exceeds 2^52.
    void quantise(double step, bool threaded = true);
    /// The integers k (anchor-major); @throw LookupError when not quantised.
    std::vector<int64_t> quantisedValues() const;
    /// @}

    const FitStats& fitStats() const { return mStats; }
    void setFitStats(const FitStats& s) { mStats = s; }

    /// Mean fitting error per active block (fraction of the value range, max over channels),
    /// in the order of ActiveBlocks::sortedBlocks(); empty when unknown. The renderer's
    /// adaptive sampling reads it (METHOD.md 8.3).
    const std::vector<float>& blockErrors() const { return mBlockErrors; }
    void setBlockErrors(std::vector<float> e) { mBlockErrors = std::move(e); }

    /// The Bezier evaluation structures; empty when the attribute was made with
    /// Extraction::Bricks (then bricks() evaluates it).
    const BezierField& field() const { return mField; }
    /// With Extraction::Bricks, the attribute as bricks of uniform B-spline coefficients
    /// (shared by copies); else null.
    const BrickField* bricks() const { return mBricks.get(); }
    Extraction extraction() const { return mExtraction; }

private:
    Attribute() = default;
    /// @throw ValueError for an empty name or a background of the wrong channel count.
    void checkHeader() const;
    /// @throw ValueError when isEvaluationOnly(), naming @a what cannot be done.
    void checkHasControl(const char* what) const;
    /// Round @a values to precision() in place. @throw ValueError on a size mismatch with
    /// @a anchors or a non-finite value.
    void roundValues(std::vector<double>& values, size_t anchors) const;

    std::string mName;
    AttributeType mType = AttributeType::Float;
    Precision mPrecision = Precision::Float32;
    bool mEvaluationOnly = false;
    Extraction mExtraction = Extraction::Eager;
    std::shared_ptr<const lattice::TLattice> mLattice;
    std::vector<double> mBackground;
    std::vector<double> mControl;
    double mQuantStep = 0.0;
    FitStats mStats;
    std::vector<float> mBlockErrors;
    BezierField mField;
    std::shared_ptr<const BrickField> mBricks;
};

} // namespace model
} // namespace tsvdb
