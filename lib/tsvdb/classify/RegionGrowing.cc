// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/classify/RegionGrowing.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>
#include <tsvdb/util/Parse.h>

#include <cmath>
#include <deque>
#include <sstream>

namespace tsvdb {
namespace classify {

namespace {

double number(const std::string& s, const std::string& spec)
{
    return util::parseNumber(s, "feature '" + spec + "'");
}

const openvdb::Coord kNeighbours[6] = {openvdb::Coord(1, 0, 0), openvdb::Coord(-1, 0, 0), openvdb::Coord(0, 1, 0),
                                       openvdb::Coord(0, -1, 0), openvdb::Coord(0, 0, 1), openvdb::Coord(0, 0, -1)};

} // namespace

Feature parseFeature(const std::string& spec)
{
    // NAME:LO:HI:SEEDS (the name may not contain ':')
    std::vector<std::string> parts;
    std::stringstream is(spec);
    std::string p;
    while (std::getline(is, p, ':')) parts.push_back(p);
    if (parts.size() != 4 || parts[0].empty())
        throw ValueError("feature '" + spec + "': expected NAME:LO:HI:I,J,K[;I,J,K...]");
    Feature f;
    f.name = parts[0];
    f.lo = number(parts[1], spec);
    f.hi = number(parts[2], spec);
    if (!(f.lo <= f.hi)) throw ValueError("feature '" + spec + "': expected LO <= HI");
    std::stringstream ss(parts[3]);
    std::string seed;
    while (std::getline(ss, seed, ';')) {
        std::vector<std::string> c;
        std::stringstream cs(seed);
        std::string x;
        while (std::getline(cs, x, ',')) c.push_back(x);
        if (c.size() != 3) throw ValueError("feature '" + spec + "': a seed is I,J,K, got '" + seed + "'");
        int v[3];
        for (int a = 0; a < 3; ++a) {
            const double d = number(c[size_t(a)], spec);
            if (d != std::floor(d) || std::abs(d) > 1e9) throw ValueError("feature '" + spec + "': seed coordinates are integers");
            v[a] = int(d);
        }
        f.seeds.emplace_back(v[0], v[1], v[2]);
    }
    if (f.seeds.empty()) throw ValueError("feature '" + spec + "': no seed");
    return f;
}

Classification classify(const openvdb::FloatGrid& grid, const std::vector<Feature>& features, bool threaded)
{
    if (features.empty()) throw ValueError("no features to classify");
    const openvdb::CoordBBox box = grid.evalActiveVoxelBoundingBox();
    if (box.empty()) throw ValueError("grid '" + grid.getName() + "' has no active voxels");
    Classification out;
    out.features.resize(features.size());
    std::vector<openvdb::Int32Tree::Ptr> depth(features.size());

    util::forRange(features.size(), threaded, 1, [&](size_t b, size_t e) {
        for (size_t k = b; k < e; ++k) {
            const Feature& f = features[k];
            FeatureResult& fr = out.features[k];
            auto acc = grid.getConstAccessor();
            openvdb::MaskTree region(false);
            openvdb::tree::ValueAccessor<openvdb::MaskTree> racc(region);
            auto inRange = [&](const openvdb::Coord& c) {
                if (!box.isInside(c)) return false;
                const double v = acc.getValue(c);
                return v >= f.lo && v <= f.hi;
            };
            std::deque<openvdb::Coord> queue;
            for (const openvdb::Coord& s : f.seeds) {
                if (!inRange(s)) {
                    fr.rejectedSeeds.push_back(s);
                    continue;
                }
                if (!racc.isValueOn(s)) {
                    racc.setValueOn(s);
                    queue.push_back(s);
                }
            }
            std::vector<openvdb::Coord> members;
            while (!queue.empty()) {
                const openvdb::Coord c = queue.front();
                queue.pop_front();
                members.push_back(c);
                for (const openvdb::Coord& d : kNeighbours) {
                    const openvdb::Coord n = c + d;
                    if (racc.isValueOn(n) || !inRange(n)) continue;
                    racc.setValueOn(n);
                    queue.push_back(n);
                }
            }
            fr.grown = members.size();
            // Erosion depth: 1 on the region's boundary (a 6-neighbour outside), +1 per
            // erosion survived, by breadth-first search inwards.
            depth[k].reset(new openvdb::Int32Tree(0));
            openvdb::tree::ValueAccessor<openvdb::Int32Tree> dacc(*depth[k]);
            for (const openvdb::Coord& c : members) {
                bool boundary = false;
                for (const openvdb::Coord& d : kNeighbours) boundary = boundary || !racc.isValueOn(c + d);
                if (boundary) {
                    dacc.setValue(c, 1);
                    queue.push_back(c);
                }
            }
            while (!queue.empty()) {
                const openvdb::Coord c = queue.front();
                queue.pop_front();
                const int32_t dc = dacc.getValue(c);
                for (const openvdb::Coord& d : kNeighbours) {
                    const openvdb::Coord n = c + d;
                    if (!racc.isValueOn(n) || dacc.isValueOn(n)) continue;
                    dacc.setValue(n, dc + 1);
                    queue.push_back(n);
                }
            }
        }
    });

    // Which features claim each voxel (bit k = feature k), and pairwise overlap counts.
    if (features.size() > 31) throw ValueError("at most 31 features");
    openvdb::Int32Tree claims(0);
    openvdb::tree::ValueAccessor<openvdb::Int32Tree> cacc(claims);
    for (size_t k = 0; k < features.size(); ++k)
        for (auto it = depth[k]->cbeginValueOn(); it; ++it)
            cacc.setValue(it.getCoord(), cacc.getValue(it.getCoord()) | int32_t(1u << k));
    const size_t nf = features.size();
    std::vector<uint64_t> both(nf * nf, 0);
    for (auto it = claims.cbeginValueOn(); it; ++it) {
        const uint32_t m = uint32_t(*it);
        if ((m & (m - 1)) == 0) continue;
        for (size_t i = 0; i < nf; ++i)
            if (m & (1u << i))
                for (size_t j = 0; j < nf; ++j)
                    if (j != i && (m & (1u << j))) ++both[i * nf + j];
    }
    // Feature i is nested in j when (nearly) all of i lies in j: then i wins their overlap.
    auto nestedIn = [&](size_t i, size_t j) {
        return out.features[i].grown > 0 && double(both[i * nf + j]) >= 0.95 * double(out.features[i].grown) &&
               out.features[i].grown < out.features[j].grown;
    };
    std::vector<openvdb::tree::ValueAccessor<const openvdb::Int32Tree>> daccs;
    for (const auto& d : depth) daccs.emplace_back(*d);
    auto gacc = grid.getConstAccessor();
    out.labels = openvdb::Int32Grid::create(0);
    out.labels->setTransform(grid.transform().copy());
    out.labels->setName("labels");
    out.labels->setGridClass(openvdb::GRID_UNKNOWN);
    auto lacc = out.labels->getAccessor();
    for (auto it = claims.cbeginValueOn(); it; ++it) {
        const uint32_t m = uint32_t(*it);
        const openvdb::Coord c = it.getCoord();
        size_t pick = nf;
        if ((m & (m - 1)) == 0) {
            for (size_t k = 0; k < nf; ++k)
                if (m & (1u << k)) pick = k;
        } else {
            ++out.overlapVoxels;
            // A feature nested in every other claimant wins (the smallest such one).
            for (size_t i = 0; i < nf; ++i) {
                if (!(m & (1u << i))) continue;
                bool nested = true;
                for (size_t j = 0; j < nf && nested; ++j)
                    if (j != i && (m & (1u << j))) nested = nestedIn(i, j);
                if (nested && (pick == nf || out.features[i].grown < out.features[pick].grown)) pick = i;
            }
            if (pick == nf) {
                // Neighbours whose threshold intervals overlap: erosion depth decides, then the
                // value's distance to each interval's centre, then feature order.
                const double v = gacc.getValue(c);
                int32_t bestDepth = -1;
                double bestDist = 0.0;
                for (size_t k = 0; k < nf; ++k) {
                    if (!(m & (1u << k))) continue;
                    const int32_t d = daccs[k].getValue(c);
                    const double dist = std::abs(v - 0.5 * (features[k].lo + features[k].hi));
                    if (d > bestDepth || (d == bestDepth && dist < bestDist)) {
                        bestDepth = d;
                        bestDist = dist;
                        pick = k;
                    }
                }
            }
        }
        if (pick < nf) lacc.setValue(c, int32_t(pick + 1));
    }
    for (auto it = out.labels->tree().cbeginValueOn(); it; ++it)
        if (*it > 0) ++out.features[size_t(*it - 1)].labelled;
    for (size_t k = 0; k < features.size(); ++k)
        out.labels->insertMeta("label." + std::to_string(k + 1), openvdb::StringMetadata(features[k].name));
    return out;
}

} // namespace classify
} // namespace tsvdb
