// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/Quantise.h>

#include <tsvdb/Exception.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <optional>

namespace tsvdb {
namespace fit {

QuantisationResult quantiseWithinTolerance(model::Attribute& attr, const SampleSource& src, double range,
                                           double tolerance, const ErrorStats& fitError, bool threaded,
                                           const std::function<bool()>& cancel)
{
    const size_t ncell = attr.lattice().cellCount();
    if (fitError.cellMaxError.size() != ncell)
        throw ValueError("quantiseWithinTolerance: the fit's error measurement does not match the lattice");
    const std::vector<double> exact = attr.controlValues();
    const double fitMaxError = fitError.maxError;
    const double budget = fitMaxError < tolerance ? tolerance - fitMaxError : 0.1 * tolerance;
    const double q0 = 2.0 * budget * range;
    auto stepOf = [q0](int j) { return q0 * std::pow(2.0, double(j) / kQuantisationStepsPerOctave); };
    // Cells by decreasing fitted max error (ties by index): the cells a trial must evaluate
    // are a prefix of this order.
    std::vector<uint32_t> byError(ncell);
    std::iota(byError.begin(), byError.end(), 0u);
    const std::vector<float>& cellMax = fitError.cellMaxError;
    std::stable_sort(byError.begin(), byError.end(),
                     [&](uint32_t a, uint32_t b) { return cellMax[a] > cellMax[b]; });
    QuantisationResult out;
    auto apply = [&](int j) {
        attr.setControlValues(exact, threaded);
        attr.quantise(stepOf(j), threaded);
    };
    // The measurement of the latest passing trial that evaluated every cell (its step lo's,
    // when that trial was the last to pass), which the final measurement need not repeat.
    std::optional<ErrorStats> passed;
    int passedAt = -1;
    auto trial = [&](int j) {
        if (cancel && cancel()) throw Cancelled("fit cancelled");
        apply(j);
        ++out.trials;
        // A sample can pass the tolerance only where the fit's error exceeds tolerance - q / 2
        // (less a margin for the float per-cell maxima and evaluation rounding).
        const double threshold = tolerance - 0.5 * stepOf(j) / range - 1e-4 * tolerance;
        size_t n = 0;
        while (n < ncell && double(cellMax[byError[n]]) > threshold) ++n;
        out.candidateCells += n;
        // The worst cells first (a failing step fails there), the rest in lattice order,
        // which keeps a root's cells together.
        const size_t head = std::min(n, kErrorWithinSerialHead);
        std::vector<uint32_t> cells(byError.begin(), byError.begin() + std::ptrdiff_t(head));
        if (n < ncell) {
            cells.insert(cells.end(), byError.begin() + std::ptrdiff_t(head), byError.begin() + std::ptrdiff_t(n));
            std::sort(cells.begin() + std::ptrdiff_t(head), cells.end());
            return errorWithin(attr, src, range, tolerance, cells, threaded);
        }
        // Every cell to check (a step large against what the fit left of the tolerance): after
        // the worst cells, the whole measurement, which stops at the first sample above the
        // tolerance as errorWithin does and, where the step passes, is the statistics to report.
        if (!errorWithin(attr, src, range, tolerance, cells, threaded)) return false;
        std::optional<ErrorStats> m = measureErrorWithin(attr, src, range, tolerance, threaded);
        if (!m) return false;
        passed = std::move(m);
        passedAt = j;
        return true;
    };
    // Bisection for the largest passing j: j = 0 passes by construction where the fit is
    // within the tolerance; kQuantisationSteps + 1 stands for "too large".
    int lo = 0, hi = kQuantisationSteps + 1;
    while (hi - lo > 1) {
        const int mid = (lo + hi) / 2;
        if (trial(mid)) lo = mid;
        else hi = mid;
    }
    apply(lo);
    out.step = stepOf(lo);
    if (passedAt == lo) {
        out.err = std::move(*passed); // the same control values, measured by the same pass
    } else {
        out.err = measureError(attr, src, range, threaded);
        out.finalMeasurement = true;
    }
    return out;
}

} // namespace fit
} // namespace tsvdb
