// SPDX-License-Identifier: Apache-2.0
/// @file FitStats.h
/// @brief Fit statistics stored with each attribute (thesis Table 1), shown by tsinfo.
#pragma once

#include <cstdint>
#include <vector>

namespace tsvdb {
namespace model {

/// One refinement iteration of a fit.
struct IterationStats {
    uint64_t controlPoints = 0;
    double maxError = 0.0;  ///< max |M - Q| as a fraction of the value range
    double meanError = 0.0; ///< mean |M - Q| as a fraction of the value range
    double seconds = 0.0;
    bool operator==(const IterationStats& o) const
    {
        return controlPoints == o.controlPoints && maxError == o.maxError &&
               meanError == o.meanError && seconds == o.seconds;
    }
};

/// Summary of how an attribute was fitted. Errors are fractions of (valueMax - valueMin).
struct FitStats {
    bool valid = false; ///< false: the attribute was not made by a fit
    uint64_t sampleCount = 0;
    double valueMin = 0.0, valueMax = 0.0;
    uint64_t controlPoints = 0;
    double maxError = 0.0, meanError = 0.0, rmse = 0.0;
    double tolerance = 0.0;
    bool toleranceReached = false;
    double smoothing = 0.0;
    double seconds = 0.0;
    std::vector<IterationStats> iterations;

    bool operator==(const FitStats& o) const
    {
        return valid == o.valid && sampleCount == o.sampleCount && valueMin == o.valueMin &&
               valueMax == o.valueMax && controlPoints == o.controlPoints &&
               maxError == o.maxError && meanError == o.meanError && rmse == o.rmse &&
               tolerance == o.tolerance && toleranceReached == o.toleranceReached &&
               smoothing == o.smoothing && seconds == o.seconds && iterations == o.iterations;
    }
};

} // namespace model
} // namespace tsvdb
