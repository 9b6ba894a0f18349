// SPDX-License-Identifier: Apache-2.0
/// @file ModelSampler.h
/// @brief Sampling one attribute of a model in the style of openvdb::tools::GridSampler:
/// isSample / wsSample (index- and world-space points), isGradient / wsGradient, and batched
/// variants over arrays of points.
///
/// A sampler holds a pointer to the model (which must outlive it) and its own scratch: the
/// element of the last lookup (a point in the same element skips the octree walk), an
/// accessor into the active-block mask and the buffers of the batched calls. It is therefore
/// cheap to copy and, like an OpenVDB ValueAccessor, not to be shared between threads: copy
/// it into each task, e.g.
/// @code
/// tsvdb::ModelSampler<float> proto(model, "density");
/// tbb::parallel_for(leafManager.leafRange(), [&](const auto& range) {
///     tsvdb::ModelSampler<float> s = proto; // per-thread scratch, shared model
///     for (auto leaf = range.begin(); leaf; ++leaf)
///         for (auto v = leaf->beginValueOn(); v; ++v)
///             v.setValue(s.wsSample(xform.indexToWorld(v.getCoord())));
/// });
/// @endcode
/// Values are those of model::TSplineVolume::evalIndex / evalWorld, bit for bit: the
/// background outside the domain and, when masked (the default), outside the active blocks
/// (and the active voxels of a model with a voxel mask).
/// ValueT is float or double for a scalar attribute, openvdb::Vec3s or Vec3d for a colour
/// (vector) attribute. Gradients (scalar attributes only) are in the coordinates of the query:
/// index units for isGradient, world units for wsGradient.
#pragma once

#include <tsvdb/Exception.h>
#include <tsvdb/model/TSplineVolume.h>

#include <openvdb/math/Vec3.h>
#include <openvdb/openvdb.h>

#include <algorithm>
#include <string>
#include <type_traits>
#include <vector>

namespace tsvdb {

template <typename ValueT = float> class ModelSampler {
public:
    using ValueType = ValueT;
    using ScalarType = typename openvdb::VecTraits<ValueT>::ElementType;
    using GradientType = openvdb::math::Vec3<ScalarType>;
    using Vec3d = openvdb::math::Vec3d;
    static constexpr bool kIsVector = openvdb::VecTraits<ValueT>::IsVec;
    static_assert(std::is_floating_point<ScalarType>::value, "ModelSampler: float, double, Vec3s or Vec3d values");
    static_assert(!kIsVector || openvdb::VecTraits<ValueT>::Size == 3, "ModelSampler: vectors have 3 components");

    /// Sample attribute @a attribute of @a model. With @a masked false, points inside the
    /// domain but outside the active blocks take the model's value instead of the background.
    /// @throw LookupError for an unknown attribute, ValueError when its channel count is not
    /// that of ValueT.
    ModelSampler(const model::TSplineVolume& model, const std::string& attribute, bool masked = true)
        : ModelSampler(model, model.attributeIndex(attribute), masked)
    {}
    ModelSampler(const model::TSplineVolume& model, size_t attributeIndex, bool masked = true)
        : mModel(&model), mAttr(attributeIndex), mMasked(masked && !model.activeBlocks().empty()),
          mVoxelLevel(model.activeBlocks().hasVoxelMask()),
          mBlocks(mVoxelLevel ? *model.activeBlocks().voxelMask() : model.activeBlocks().tree())
    {
        const model::Attribute& a = model.attribute(attributeIndex);
        const int want = kIsVector ? 3 : 1;
        if (a.channels() != want)
            throw ValueError("attribute '" + a.name() + "' has " + std::to_string(a.channels()) +
                             " channel(s); sample it with a " + (a.channels() == 3 ? "Vec3s or Vec3d" : "float or double") +
                             " ModelSampler");
    }
    /// A copy shares the model and starts with its own, empty scratch.
    ModelSampler(const ModelSampler& o)
        : mModel(o.mModel), mAttr(o.mAttr), mMasked(o.mMasked), mVoxelLevel(o.mVoxelLevel), mBlocks(o.mBlocks.tree())
    {}
    ModelSampler& operator=(const ModelSampler& o)
    {
        if (this != &o) {
            mModel = o.mModel;
            mAttr = o.mAttr;
            mMasked = o.mMasked;
            mVoxelLevel = o.mVoxelLevel;
            mBlocks = BlockAccessor(o.mBlocks.tree());
            mCursor = model::BezierField::Cursor();
        }
        return *this;
    }

    const model::TSplineVolume& model() const { return *mModel; }
    const model::Attribute& attribute() const { return mModel->attribute(mAttr); }
    size_t attributeIndex() const { return mAttr; }

    /// Whether index point @a ijk takes the model's value (inside the domain and, when
    /// masked, an active block) rather than the background.
    bool isActive(const Vec3d& ijk) const
    {
        const lattice::IntBox d = mModel->domain();
        for (int a = 0; a < 3; ++a)
            if (!(ijk[a] >= d.lo[a] && ijk[a] <= d.hi[a])) return false;
        return !mMasked || inActiveBlock(ijk);
    }

    /// @name One point
    /// @{
    ValueT isSample(const Vec3d& ijk) const
    {
        model::EvalResult r;
        evalIndex(ijk, 0, r);
        return toValue(r);
    }
    ValueT wsSample(const Vec3d& xyz) const { return isSample(mModel->worldToIndex(xyz)); }
    /// Gradient in index units (scalar attributes).
    GradientType isGradient(const Vec3d& ijk) const
    {
        static_assert(!kIsVector, "ModelSampler: gradients of scalar attributes only");
        model::EvalResult r;
        evalIndex(ijk, 1, r);
        return GradientType(ScalarType(r.grad[0][0]), ScalarType(r.grad[0][1]), ScalarType(r.grad[0][2]));
    }
    /// Gradient in world units (scalar attributes).
    GradientType wsGradient(const Vec3d& xyz) const
    {
        static_assert(!kIsVector, "ModelSampler: gradients of scalar attributes only");
        model::EvalResult r;
        if (evalIndex(mModel->worldToIndex(xyz), 1, r)) mModel->derivativesToWorld(1, 1, r);
        return GradientType(ScalarType(r.grad[0][0]), ScalarType(r.grad[0][1]), ScalarType(r.grad[0][2]));
    }
    /// Value, gradient and Hessian (xx, yy, zz, xy, xz, yz) at world point @a xyz, world units.
    /// @return whether the point takes the model's value (isActive).
    bool wsEval(const Vec3d& xyz, int order, model::EvalResult& out) const
    {
        const bool inside = evalIndex(mModel->worldToIndex(xyz), order, out);
        if (inside && order > 0) mModel->derivativesToWorld(attribute().channels(), order, out);
        return inside;
    }
    /// @}

    /// @name Many points (one thread; prefetching, see model::BezierField::evalBatch)
    /// Results are those of the one-point calls, bit for bit; call from several threads with a
    /// sampler each, on separate ranges.
    /// @{
    void isSample(const Vec3d* ijk, size_t n, ValueT* out) const { batch(ijk, n, false, 0, out, nullptr); }
    void wsSample(const Vec3d* xyz, size_t n, ValueT* out) const { batch(xyz, n, true, 0, out, nullptr); }
    /// Index-space gradients, and the values too when @a values is not null.
    void isGradient(const Vec3d* ijk, size_t n, GradientType* out, ValueT* values = nullptr) const
    {
        static_assert(!kIsVector, "ModelSampler: gradients of scalar attributes only");
        batch(ijk, n, false, 1, values, out);
    }
    /// World-space gradients, and the values too when @a values is not null.
    void wsGradient(const Vec3d* xyz, size_t n, GradientType* out, ValueT* values = nullptr) const
    {
        static_assert(!kIsVector, "ModelSampler: gradients of scalar attributes only");
        batch(xyz, n, true, 1, values, out);
    }
    /// @}

private:
    static constexpr size_t kChunk = 256;

    bool inActiveBlock(const Vec3d& ijk) const
    {
        const openvdb::Coord v = openvdb::Coord::round(ijk);
        return mBlocks.isValueOn(mVoxelLevel ? v : mModel->activeBlocks().blockOf(v));
    }
    /// TSplineVolume::evalIndex through this sampler's cursor and accessor.
    bool evalIndex(const Vec3d& ijk, int order, model::EvalResult& r) const
    {
        // A model of materials: through the model, which picks the part (the cursor follows one field).
        if (mModel->partCount() > 1) return mModel->evalIndex(mAttr, ijk, order, r, mMasked);
        const model::Attribute& a = attribute();
        const model::BrickField* bricks = a.bricks(); // Extraction::Bricks: they evaluate it
        if ((mMasked && !inActiveBlock(ijk)) ||
            !(bricks ? bricks->eval(ijk, order, r) : a.field().eval(ijk, order, r, mCursor))) {
            r = model::EvalResult();
            for (int c = 0; c < a.channels(); ++c) r.value[c] = a.background()[size_t(c)];
            return false;
        }
        return true;
    }
    static ValueT toValue(const model::EvalResult& r)
    {
        if constexpr (kIsVector) return ValueT(ScalarType(r.value[0]), ScalarType(r.value[1]), ScalarType(r.value[2]));
        else return ValueT(r.value[0]);
    }
    void batch(const Vec3d* p, size_t n, bool world, int order, ValueT* values, GradientType* grads) const
    {
        mResults.resize(kChunk);
        if (world) mIndex.resize(kChunk);
        for (size_t first = 0; first < n; first += kChunk) {
            const size_t m = std::min(kChunk, n - first);
            const Vec3d* q = p + first;
            if (world) {
                for (size_t i = 0; i < m; ++i) mIndex[i] = mModel->worldToIndex(q[i]);
                q = mIndex.data();
            }
            mModel->evalIndexBatch(mAttr, q, m, order, mResults.data(), mMasked, /*threaded=*/false);
            for (size_t i = 0; i < m; ++i) {
                model::EvalResult& r = mResults[i];
                if (values) values[first + i] = toValue(r);
                if (grads) {
                    if (world) mModel->derivativesToWorld(1, 1, r);
                    grads[first + i] = GradientType(ScalarType(r.grad[0][0]), ScalarType(r.grad[0][1]),
                                                    ScalarType(r.grad[0][2]));
                }
            }
        }
    }

    const model::TSplineVolume* mModel;
    size_t mAttr;
    bool mMasked;
    bool mVoxelLevel; ///< mBlocks reads the voxel mask (ActiveBlocks::voxelMask), not the blocks
    /// Not registered with the tree (copies cost no locking); the model is not modified while
    /// it is sampled.
    using BlockAccessor = openvdb::tree::ValueAccessor<const openvdb::MaskTree, /*IsSafe=*/false>;
    mutable BlockAccessor mBlocks;
    mutable model::BezierField::Cursor mCursor;
    mutable std::vector<model::EvalResult> mResults;
    mutable std::vector<Vec3d> mIndex;
};

} // namespace tsvdb
