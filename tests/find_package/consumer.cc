// SPDX-License-Identifier: Apache-2.0
// Builds a one-cell model, writes and reads it, and evaluates it: the library works downstream.
#include <tsvdb/Version.h>
#include <tsvdb/io/TsFile.h>

#include <cmath>
#include <cstdio>

int main(int argc, char** argv)
{
    if (argc < 2) return 2;
    using namespace tsvdb;
    model::TSplineVolume m(lattice::Coord(0), 8, lattice::Coord(1));
    model::Attribute a("density", model::AttributeType::Float, m.makeLattice(), {0.0});
    a.setControlValues(std::vector<double>(a.lattice().anchorCount(), 0.5));
    m.addAttribute(a);
    io::writeModel(m, argv[1]);
    const model::TSplineVolume r = io::readModel(argv[1]);
    model::EvalResult e;
    r.evalIndex(0, {4, 4, 4}, 0, e);
    std::printf("tsvdb %s: value %g\n", libraryVersion(), e.value[0]);
    return std::abs(e.value[0] - 0.5) < 1e-6 ? 0 : 1;
}
