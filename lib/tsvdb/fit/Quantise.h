// SPDX-License-Identifier: Apache-2.0
/// @file Quantise.h
/// @brief The quantisation step of a fitted attribute under the user's error bound: the part of
/// the tolerance the fit left unused goes to the quantiser (io/ControlCoding.h codes the
/// quantised values compactly).
#pragma once

#include <functional>

#include <tsvdb/fit/Fitter.h>

namespace tsvdb {
namespace fit {

struct QuantisationResult {
    double step = 0.0; ///< value units
    ErrorStats err;    ///< of the quantised model, over every sample
    int trials = 0;               ///< steps tried (each over the cells that could fail)
    bool finalMeasurement = false; ///< whether the chosen step was measured again (else its trial's measurement)
    uint64_t candidateCells = 0;  ///< cells the trials had to check (each trial stops at its first failing sample)
};

/// Quantise the control values of @a attr (fitted to @a src; @a fitError its measurement,
/// fractions of @a range, with per-cell maxima) with the largest step
/// q0 * 2^(j / kQuantisationStepsPerOctave), j = 0..kQuantisationSteps, whose max error over every sample stays within @a tolerance.
/// q0 = 2 (tolerance - fit max error) range is the step that cannot exceed the tolerance
/// (every control value moves by at most q0 / 2 and the basis is a non-negative partition of
/// unity); the quantisation errors of neighbouring control values mostly cancel, so larger
/// steps usually still fit, and a bisection over j (about six trials) finds the largest that
/// does. Where the fit missed the tolerance, q0 = 0.2 tolerance range (the error may grow by a
/// tenth of the tolerance).
///
/// A trial with step q evaluates only the cells whose fitted max error exceeds
/// tolerance - q / 2 (no other sample can pass the tolerance, by the same bound), those with
/// the largest errors first, and stops at the first sample above the tolerance: a failing
/// step usually costs a few cells, a passing one the cells near the fit's worst. Where every
/// cell could fail (a step large against what the fit left of the tolerance), a trial past
/// the worst cells is a measurement of every sample that stops at the first one above the
/// tolerance; the statistics returned are then those of the last passing trial when it tried
/// the chosen step, else of one more measurement of every sample. Deterministic.
/// @a cancel (may be empty) is polled before each trial; when it returns true this throws
/// tsvdb::Cancelled.
QuantisationResult quantiseWithinTolerance(model::Attribute& attr, const SampleSource& src, double range,
                                           double tolerance, const ErrorStats& fitError, bool threaded = true,
                                           const std::function<bool()>& cancel = {});

/// Steps per doubling in quantiseWithinTolerance's search (step j is q0 * 2^(j / this)).
constexpr int kQuantisationStepsPerOctave = 8;
/// The largest j tried by quantiseWithinTolerance (steps up to 16 q0).
constexpr int kQuantisationSteps = 4 * kQuantisationStepsPerOctave;

} // namespace fit
} // namespace tsvdb
