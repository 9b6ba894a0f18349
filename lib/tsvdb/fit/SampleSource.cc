// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/SampleSource.h>

#include <tsvdb/Exception.h>

#include <algorithm>
#include <cmath>
#include <optional>
#include <type_traits>

namespace tsvdb {
namespace fit {

namespace {

template <typename T> int valueChannels() { return 1; }
template <> int valueChannels<openvdb::Vec3s>() { return 3; }
inline void put(float v, double* out) { out[0] = v; }
inline void put(double v, double* out) { out[0] = v; }
inline void put(const openvdb::Vec3s& v, double* out)
{
    out[0] = v[0];
    out[1] = v[1];
    out[2] = v[2];
}

/// Fill the entries of @a q (512 per channel, in leaf offset order) whose @a have flag is off
/// with the nearest filled entry along axis @a axis (the lower one on a tie), line by line;
/// lines with none stay empty.
void fillLeafAlong(int axis, int ch, std::vector<double>& q, std::vector<uint8_t>& have)
{
    constexpr int n = 8;
    const int stride = axis == 0 ? 64 : axis == 1 ? 8 : 1;
    const int s1 = axis == 0 ? 8 : 64, s2 = axis == 2 ? 8 : 1;
    int near[n];
    for (int b = 0; b < n; ++b)
        for (int a = 0; a < n; ++a) {
            const int base = a * s1 + b * s2;
            int count = 0;
            for (int i = 0; i < n; ++i) count += have[size_t(base + i * stride)];
            if (count == 0 || count == n) continue;
            int last = -1;
            for (int i = 0; i < n; ++i) {
                if (have[size_t(base + i * stride)]) last = i;
                near[i] = last;
            }
            last = -1;
            for (int i = n - 1; i >= 0; --i) {
                if (have[size_t(base + i * stride)]) last = i;
                if (near[i] < 0 || (last >= 0 && last - i < i - near[i])) near[i] = last;
            }
            for (int i = 0; i < n; ++i) {
                const size_t at = size_t(base + i * stride), from = size_t(base + near[i] * stride);
                if (have[at]) continue;
                for (int c = 0; c < ch; ++c) q[size_t(c) * 512 + at] = q[size_t(c) * 512 + from];
            }
            for (int i = 0; i < n; ++i) have[size_t(base + i * stride)] = 1;
        }
}

inline double channel(float v, int) { return v; }
inline double channel(double v, int) { return v; }
inline double channel(const openvdb::Vec3s& v, int c) { return v[c]; }
template <typename T> T fromChannels(const double* q, size_t stride);
template <> float fromChannels<float>(const double* q, size_t) { return float(q[0]); }
template <> double fromChannels<double>(const double* q, size_t) { return q[0]; }
template <> openvdb::Vec3s fromChannels<openvdb::Vec3s>(const double* q, size_t stride)
{
    return openvdb::Vec3s(float(q[0]), float(q[stride]), float(q[2 * stride]));
}

/// A leaf with voxels outside the voxel mask, and whether its mask edge is a step.
constexpr double kStepShareOfRange = 0.25;

template <typename GridT> class MaskedLeaves {
public:
    using LeafT = typename GridT::TreeType::LeafNodeType;
    static constexpr int kCh = std::is_same<typename GridT::ValueType, openvdb::Vec3s>::value ? 3 : 1;

    MaskedLeaves(const GridT& grid, const openvdb::MaskTree& mask)
        : mGrid(grid), mMask(mask), mAcc(grid.getConstAccessor()), q(512 * kCh), have(512)
    {
        // The value range, the background included (as the fit's: fit::sampleStats).
        const typename GridT::ValueType bg = grid.background();
        double lo[3], hi[3];
        for (int c = 0; c < kCh; ++c) lo[c] = hi[c] = channel(bg, c);
        for (auto it = grid.tree().cbeginValueOn(); it; ++it)
            for (int c = 0; c < kCh; ++c) {
                lo[c] = std::min(lo[c], channel(*it, c));
                hi[c] = std::max(hi[c], channel(*it, c));
            }
        for (int c = 0; c < kCh; ++c) mRange = std::max(mRange, hi[c] - lo[c]);
    }

    /// Load @a leaf's data (samples: its active voxels and its masked-in inactive ones at
    /// the background); false if it has no voxel outside the mask or no sample.
    bool load(const LeafT& leaf)
    {
        if (leaf.isValueMaskOn()) return false;
        mOrigin = leaf.origin();
        const typename GridT::ValueType bg = mGrid.background();
        bool masked = false, any = false;
        for (openvdb::Index i = 0; i < 512; ++i) {
            const bool on = leaf.isValueOn(i);
            have[i] = on || mMask.isValueOn(leaf.offsetToGlobalCoord(i));
            masked = masked || !have[i];
            any = any || have[i];
            const typename GridT::ValueType& v = on ? leaf.getValue(i) : bg;
            for (int c = 0; c < kCh; ++c) q[size_t(c) * 512 + i] = channel(v, c);
        }
        return masked && any;
    }

    /// Whether the loaded leaf's mask edge is a step: with the background beyond it, the
    /// data's second difference across the edge (over the pairs of samples next to a masked
    /// voxel along an axis, in this leaf or its neighbour) averages more than a quarter of the
    /// value range. A crop or a hard mask through material is one; data that fall to the
    /// background at the edge (a fog volume's rim, a ramp) are not, and extending them would
    /// only add detail to fit. The pairs reach into the neighbouring leaves, so that a leaf
    /// whose samples are one layer at its face (a crop one voxel past a leaf boundary) is
    /// judged by its data too.
    bool isStep()
    {
        double bg[3];
        for (int c = 0; c < kCh; ++c) bg[c] = channel(mGrid.background(), c);
        double sum = 0.0;
        size_t count = 0;
        const int stride[3] = {64, 8, 1};
        // The sample at leaf coordinates @a co (possibly outside the leaf): false if none.
        auto sample = [&](const int co[3], double* v) {
            if (co[0] >= 0 && co[0] < 8 && co[1] >= 0 && co[1] < 8 && co[2] >= 0 && co[2] < 8) {
                const int i = co[0] * stride[0] + co[1] * stride[1] + co[2];
                if (!have[size_t(i)]) return false;
                for (int c = 0; c < kCh; ++c) v[c] = q[size_t(c) * 512 + size_t(i)];
                return true;
            }
            return sampleOutside(mOrigin.offsetBy(co[0], co[1], co[2]), v);
        };
        for (int i = 0; i < 512; ++i) {
            if (have[size_t(i)]) continue;
            const int co[3] = {i >> 6, (i >> 3) & 7, i & 7};
            for (int a = 0; a < 3; ++a)
                for (int sgn = -1; sgn <= 1; sgn += 2) {
                    int c1[3] = {co[0], co[1], co[2]}, c2[3] = {co[0], co[1], co[2]};
                    c1[a] += sgn;
                    c2[a] += 2 * sgn;
                    double v1[3], v2[3];
                    if (!sample(c1, v1) || !sample(c2, v2)) continue;
                    double w = 0.0;
                    for (int c = 0; c < kCh; ++c) w = std::max(w, std::abs(v2[c] - 2.0 * v1[c] + bg[c]));
                    sum += w;
                    ++count;
                }
        }
        return count > 0 && sum > kStepShareOfRange * mRange * double(count);
    }

    /// Extend the loaded leaf's samples over its masked voxels (fillLeafAlong z, y, x).
    void extend()
    {
        for (int axis = 2; axis >= 0; --axis) fillLeafAlong(axis, kCh, q, have);
    }

private:
    /// The sample at @a ijk outside the loaded leaf, as the fit sees it (GridSource's
    /// Cursor::at): an active voxel or tile, or a masked-in inactive voxel of a leaf at the
    /// background; false where there is none.
    bool sampleOutside(const openvdb::Coord& ijk, double* v)
    {
        typename GridT::ValueType x;
        if (!mAcc.probeValue(ijk, x)) {
            if (!mAcc.template probeConstNode<LeafT>(ijk) || !mMask.isValueOn(ijk)) return false;
            x = mGrid.background();
        }
        for (int c = 0; c < kCh; ++c) v[c] = channel(x, c);
        return true;
    }

    const GridT& mGrid;
    openvdb::tree::ValueAccessor<const openvdb::MaskTree> mMask;
    typename GridT::ConstAccessor mAcc;
    openvdb::Coord mOrigin;

public:
    std::vector<double> q; ///< 512 values per channel
    std::vector<uint8_t> have;
    double mRange = 0.0;
};

template <typename GridT> class GridSource : public SampleSource {
public:
    GridSource(typename GridT::ConstPtr g, const openvdb::MaskTree* mask) : mGrid(std::move(g)), mMask(mask)
    {
        if (mask) buildExtension();
    }
    int channels() const override { return valueChannels<typename GridT::ValueType>(); }
    bool hasVoxelMask() const override { return mMask != nullptr; }

    class GridCursor : public Cursor {
    public:
        GridCursor(const GridT& g, const openvdb::MaskTree* mask, const typename GridT::TreeType& extension)
            : mAcc(g.getConstAccessor()), mBackground(g.background()), mExtAcc(extension)
        {
            if (mask) mMaskAcc.emplace(*mask);
        }
        bool dataAt(const openvdb::Coord& ijk, double* values) override
        {
            if (at(ijk, values)) return true;
            using LeafT = typename GridT::TreeType::LeafNodeType;
            const LeafT* leaf = mExtAcc.template probeConstNode<LeafT>(ijk);
            if (!leaf) return false;
            put(leaf->getValue(LeafT::coordToOffset(ijk)), values);
            return true;
        }
        bool at(const openvdb::Coord& ijk, double* values) override
        {
            using LeafT = typename GridT::TreeType::LeafNodeType;
            if (const LeafT* leaf = mAcc.template probeConstNode<LeafT>(ijk)) {
                const openvdb::Index off = LeafT::coordToOffset(ijk);
                if (leaf->isValueOn(off)) {
                    put(leaf->getValue(off), values);
                    return true;
                }
                if (mMaskAcc && !mMaskAcc->isValueOn(ijk)) return false; // masked: the model is the background
                put(mBackground, values);
                return true;
            }
            typename GridT::ValueType v;
            if (!mAcc.probeValue(ijk, v)) return false; // inactive tile or background
            put(v, values);
            return true;
        }

    private:
        typename GridT::ConstAccessor mAcc;
        typename GridT::ValueType mBackground;
        std::optional<openvdb::tree::ValueAccessor<const openvdb::MaskTree>> mMaskAcc;
        openvdb::tree::ValueAccessor<const typename GridT::TreeType> mExtAcc;
    };

    std::unique_ptr<Cursor> cursor() const override
    {
        return std::make_unique<GridCursor>(*mGrid, mMask, mExtension);
    }

    openvdb::CoordBBox bbox() const override
    {
        openvdb::CoordBBox bb;
        for (const auto& r : regions()) bb.expand(r);
        return bb;
    }

    std::vector<openvdb::CoordBBox> regions() const override
    {
        std::vector<openvdb::CoordBBox> out;
        for (auto it = mGrid->tree().cbeginLeaf(); it; ++it) out.push_back(it->getNodeBoundingBox());
        for (auto it = mGrid->tree().cbeginValueOn(); it; ++it) {
            if (it.isVoxelValue()) continue;
            openvdb::CoordBBox bb;
            it.getBoundingBox(bb);
            out.push_back(bb);
        }
        return out;
    }

private:
    /// dataAt's values at the masked voxels: per leaf with some, its samples extended over
    /// them where its mask edge is a step (MaskedLeaves::isStep), else the background, the
    /// value the source has there (serial, in leaf order: deterministic).
    void buildExtension()
    {
        MaskedLeaves<GridT> ml(*mGrid, *mMask);
        for (auto it = mGrid->tree().cbeginLeaf(); it; ++it) {
            if (!ml.load(*it)) continue;
            if (ml.isStep()) ml.extend();
            auto* out = mExtension.touchLeaf(it->origin());
            for (openvdb::Index i = 0; i < 512; ++i)
                out->setValueOn(i, fromChannels<typename GridT::ValueType>(ml.q.data() + i, 512));
        }
    }

    typename GridT::ConstPtr mGrid;
    const openvdb::MaskTree* mMask;
    typename GridT::TreeType mExtension;
};

template <typename GridT> double stepShare(const GridT& grid, const openvdb::MaskTree& mask)
{
    MaskedLeaves<GridT> ml(grid, mask);
    size_t masked = 0, steps = 0;
    for (auto it = grid.tree().cbeginLeaf(); it; ++it)
        if (ml.load(*it)) {
            ++masked;
            steps += ml.isStep() ? 1 : 0;
        }
    return masked ? double(steps) / double(masked) : 0.0;
}

class FiniteOnly : public SampleSource {
public:
    explicit FiniteOnly(const SampleSource& s) : mSrc(s) {}
    int channels() const override { return mSrc.channels(); }
    class FiniteCursor : public Cursor {
    public:
        FiniteCursor(std::unique_ptr<Cursor> c, int ch) : mCur(std::move(c)), mCh(ch) {}
        bool at(const openvdb::Coord& ijk, double* values) override
        {
            if (!mCur->at(ijk, values)) return false;
            for (int c = 0; c < mCh; ++c)
                if (!std::isfinite(values[c])) return false;
            return true;
        }
        bool dataAt(const openvdb::Coord& ijk, double* values) override
        {
            if (!mCur->dataAt(ijk, values)) return false;
            for (int c = 0; c < mCh; ++c)
                if (!std::isfinite(values[c])) return false;
            return true;
        }

    private:
        std::unique_ptr<Cursor> mCur;
        int mCh;
    };
    std::unique_ptr<Cursor> cursor() const override
    {
        return std::make_unique<FiniteCursor>(mSrc.cursor(), mSrc.channels());
    }
    openvdb::CoordBBox bbox() const override { return mSrc.bbox(); }
    std::vector<openvdb::CoordBBox> regions() const override { return mSrc.regions(); }
    bool hasVoxelMask() const override { return mSrc.hasVoxelMask(); }

private:
    const SampleSource& mSrc;
};

} // namespace

double maskEdgeStepShare(const openvdb::GridBase& grid, const openvdb::MaskTree& voxelMask)
{
    if (auto f = dynamic_cast<const openvdb::FloatGrid*>(&grid)) return stepShare(*f, voxelMask);
    if (auto d = dynamic_cast<const openvdb::DoubleGrid*>(&grid)) return stepShare(*d, voxelMask);
    if (auto v = dynamic_cast<const openvdb::Vec3SGrid*>(&grid)) return stepShare(*v, voxelMask);
    return 0.0;
}

std::unique_ptr<SampleSource> skipNonFinite(const SampleSource& src) { return std::make_unique<FiniteOnly>(src); }

int fittableChannels(const openvdb::GridBase& grid)
{
    if (grid.isType<openvdb::FloatGrid>() || grid.isType<openvdb::DoubleGrid>()) return 1;
    if (grid.isType<openvdb::Vec3SGrid>()) return 3;
    return 0;
}

std::vector<double> gridBackground(const openvdb::GridBase& g)
{
    if (auto f = dynamic_cast<const openvdb::FloatGrid*>(&g)) return {double(f->background())};
    if (auto d = dynamic_cast<const openvdb::DoubleGrid*>(&g)) return {d->background()};
    if (auto v = dynamic_cast<const openvdb::Vec3SGrid*>(&g))
        return {v->background()[0], v->background()[1], v->background()[2]};
    return {0.0};
}

std::unique_ptr<SampleSource> makeGridSource(openvdb::GridBase::ConstPtr grid, const openvdb::MaskTree* voxelMask)
{
    if (auto g = openvdb::GridBase::constGrid<openvdb::FloatGrid>(grid))
        return std::make_unique<GridSource<openvdb::FloatGrid>>(g, voxelMask);
    if (auto g = openvdb::GridBase::constGrid<openvdb::DoubleGrid>(grid))
        return std::make_unique<GridSource<openvdb::DoubleGrid>>(g, voxelMask);
    if (auto g = openvdb::GridBase::constGrid<openvdb::Vec3SGrid>(grid))
        return std::make_unique<GridSource<openvdb::Vec3SGrid>>(g, voxelMask);
    throw ValueError("grid '" + grid->getName() + "' has unsupported value type " + grid->valueType() +
                     " (supported: float, double, vec3s)");
}

} // namespace fit
} // namespace tsvdb
