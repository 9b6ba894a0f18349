// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/Quantise.h>

#include <cmath>
#include <map>

namespace tsvdb {
namespace fit {

QuantisationResult quantiseWithinTolerance(model::Attribute& attr, const SampleSource& src, double range,
                                           double tolerance, double fitMaxError, bool threaded)
{
    const std::vector<double> exact = attr.controlValues();
    const double budget = fitMaxError < tolerance ? tolerance - fitMaxError : 0.1 * tolerance;
    const double q0 = 2.0 * budget * range;
    auto stepOf = [q0](int j) { return q0 * std::pow(2.0, 0.25 * j); };
    QuantisationResult out;
    std::map<int, ErrorStats> measured;
    int applied = -1; // the j whose step the attribute holds now
    auto tryStep = [&](int j) {
        applied = j;
        attr.setControlValues(exact, threaded);
        attr.quantise(stepOf(j), threaded);
        measured[j] = measureError(attr, src, range, threaded);
        ++out.measurements;
        return measured[j].maxError <= tolerance;
    };
    // Bisection for the largest passing j: j = 0 passes by construction (up to rounding, which
    // its measurement confirms), kQuantisationSteps + 1 stands for "too large".
    int lo = 0, hi = kQuantisationSteps + 1;
    while (hi - lo > 1) {
        const int mid = (lo + hi) / 2;
        if (tryStep(mid)) lo = mid;
        else hi = mid;
    }
    if (!measured.count(lo)) tryStep(lo);
    if (applied != lo) {
        attr.setControlValues(exact, threaded);
        attr.quantise(stepOf(lo), threaded);
    }
    out.step = stepOf(lo);
    out.err = std::move(measured[lo]);
    return out;
}

} // namespace fit
} // namespace tsvdb
