// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/SampleSource.h>

#include <tsvdb/Exception.h>

#include <cmath>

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

template <typename GridT> class GridSource : public SampleSource {
public:
    explicit GridSource(typename GridT::ConstPtr g) : mGrid(std::move(g)) {}
    int channels() const override { return valueChannels<typename GridT::ValueType>(); }

    class GridCursor : public Cursor {
    public:
        explicit GridCursor(const GridT& g) : mAcc(g.getConstAccessor()), mBackground(g.background()) {}
        bool at(const openvdb::Coord& ijk, double* values) override
        {
            using LeafT = typename GridT::TreeType::LeafNodeType;
            if (const LeafT* leaf = mAcc.template probeConstNode<LeafT>(ijk)) {
                const openvdb::Index off = LeafT::coordToOffset(ijk);
                put(leaf->isValueOn(off) ? leaf->getValue(off) : mBackground, values);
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
    };

    std::unique_ptr<Cursor> cursor() const override { return std::make_unique<GridCursor>(*mGrid); }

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
    typename GridT::ConstPtr mGrid;
};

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

private:
    const SampleSource& mSrc;
};

} // namespace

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

std::unique_ptr<SampleSource> makeGridSource(openvdb::GridBase::ConstPtr grid)
{
    if (auto g = openvdb::GridBase::constGrid<openvdb::FloatGrid>(grid))
        return std::make_unique<GridSource<openvdb::FloatGrid>>(g);
    if (auto g = openvdb::GridBase::constGrid<openvdb::DoubleGrid>(grid))
        return std::make_unique<GridSource<openvdb::DoubleGrid>>(g);
    if (auto g = openvdb::GridBase::constGrid<openvdb::Vec3SGrid>(grid))
        return std::make_unique<GridSource<openvdb::Vec3SGrid>>(g);
    throw ValueError("grid '" + grid->getName() + "' has unsupported value type " + grid->valueType() +
                     " (supported: float, double, vec3s)");
}

} // namespace fit
} // namespace tsvdb
