// SPDX-License-Identifier: Apache-2.0
// Writes a few small valid .ts models as a seed corpus for the fuzzer: format version 2 with
// quantised and lossless control values, and version 1; and one small file of a large
// lattice (1-voxel cells on 48^3), whose finest level the reader decodes in parallel chunks.
#include <tsvdb/io/TsFile.h>

#include <random>
#include <string>

int main(int argc, char** argv)
{
    using namespace tsvdb;
    const std::string dir = argc > 1 ? argv[1] : ".";
    std::mt19937_64 rng(1);
    for (int k = 0; k < 4; ++k) {
        lattice::TLattice lat(lattice::Coord(0), 4, lattice::Coord(1 + k % 2, 1, 1));
        for (int s = 0; s < 2 * k; ++s) {
            for (size_t n = 0; n < lat.nodes().size(); ++n)
                if (lat.nodes()[n].isLeaf() && lat.nodes()[n].size > 1 && rng() % 3 == 0) {
                    lat.split(int32_t(n));
                    break;
                }
        }
        model::TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
        model::Attribute a("a", k % 2 ? model::AttributeType::Vec3 : model::AttributeType::Float, lat,
                           std::vector<double>(k % 2 ? 3 : 1, 0.0));
        std::vector<double> v = a.controlValues();
        for (double& x : v) x = double(rng() % 1000) / 100.0;
        a.setControlValues(v);
        m.addAttribute(a);
        m.activeBlocks().setActive(openvdb::Coord(0));
        m.attribute(0).setBlockErrors({0.01f});
        m.setMeta("k", std::to_string(k));
        io::WriteOptions v1;
        v1.version = 1;
        io::writeModel(m, dir + "/seed" + std::to_string(k) + "_v1.ts", v1);
        io::writeModel(m, dir + "/seed" + std::to_string(k) + "_lossless.ts");
        m.attribute(0).quantise(0.05 * (k + 1));
        io::writeModel(m, dir + "/seed" + std::to_string(k) + ".ts");
    }
    {
        lattice::TLattice lat(lattice::Coord(0), 8, lattice::Coord(6, 6, 6));
        lat.refineUniform(1);
        lat.build(false);
        model::TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
        model::Attribute a("density", model::AttributeType::Float, lat, std::vector<double>(1, 0.0));
        std::vector<double> v = a.controlValues();
        for (size_t i = 0; i < v.size(); ++i) {
            const lattice::Coord p = lat.anchors()[i].position;
            v[i] = p[0] > 24 ? 0.0 : 0.25 * double(p[1] / 8) + (i % 997 == 0 ? 3.0 : 0.0);
        }
        a.setControlValues(v);
        m.addAttribute(a);
        m.activeBlocks().setActive(openvdb::Coord(0));
        m.attribute(0).setBlockErrors({0.01f});
        m.attribute(0).quantise(0.25);
        io::writeModel(m, dir + "/seed_large_lattice.ts");
    }
    return 0;
}
