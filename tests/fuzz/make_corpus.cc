// SPDX-License-Identifier: Apache-2.0
// Writes a few small valid .ts models as a seed corpus for the fuzzer.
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
        m.addAttribute(a);
        m.activeBlocks().setActive(openvdb::Coord(0));
        m.setMeta("k", std::to_string(k));
        io::writeModel(m, dir + "/seed" + std::to_string(k) + ".ts");
    }
    return 0;
}
