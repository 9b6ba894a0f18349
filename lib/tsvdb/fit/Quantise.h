// SPDX-License-Identifier: Apache-2.0
/// @file Quantise.h
/// @brief The quantisation step of a fitted attribute under the user's error bound: the part of
/// the tolerance the fit left unused goes to the quantiser (io/ControlCoding.h codes the
/// quantised values compactly).
#pragma once

#include <tsvdb/fit/Fitter.h>

namespace tsvdb {
namespace fit {

struct QuantisationResult {
    double step = 0.0; ///< value units
    ErrorStats err;    ///< of the quantised model, over every sample
    int measurements = 0;
};

/// Quantise the control values of @a attr (fitted to @a src with max error @a fitMaxError,
/// fractions of @a range) with the largest step q0 * 2^(j/4), j = 0..kQuantisationSteps, whose measured max
/// error over every sample stays within @a tolerance. q0 = 2 (tolerance - fitMaxError) range is
/// the step that cannot exceed the tolerance (every control value moves by at most q0 / 2 and
/// the basis is a non-negative partition of unity); the quantisation errors of neighbouring
/// control values mostly cancel, so larger steps usually still fit, and a bisection over j
/// (about five measurements) finds the largest that does. Where the fit missed the tolerance,
/// q0 = 0.2 tolerance range (the error may grow by a tenth of the tolerance). Deterministic.
QuantisationResult quantiseWithinTolerance(model::Attribute& attr, const SampleSource& src, double range,
                                           double tolerance, double fitMaxError, bool threaded = true);

/// The largest j tried by quantiseWithinTolerance (steps up to 16 q0).
constexpr int kQuantisationSteps = 16;

} // namespace fit
} // namespace tsvdb
