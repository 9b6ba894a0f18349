// SPDX-License-Identifier: Apache-2.0
#pragma once

/// Inner loops of the solver for three right-hand sides (colour), in 256-bit vectors where the
/// CPU has AVX (checked at run time; the library is built for the baseline x86-64). The three
/// channels sit in lanes 0-2 of a 4-double stride (lane 3 is padding). Each lane does the
/// scalar loop's operations in the scalar loop's order: separate IEEE multiplies and adds (no
/// fused multiply-add), so the results are bit-identical to the scalar path on any CPU.
#include <cstddef>
#include <cstdint>

namespace tsvdb {
namespace fit {
namespace kernels {

/// True when the vector kernels below may be called (an x86-64 CPU with AVX).
bool haveAvx();

/// Rows [r0, r1) of the symmetric product Y += A X over the stored lower triangle (diagonal
/// last in each row): row r adds a_rc x_c to y_r and a_rc x_r to y_c (c < r), in the order of
/// the scalar loop. @a x and @a y: 4 doubles per row (channels 0-2, lane 3 padding).
void symmetricRows4(const int32_t* outer, const int32_t* inner, const float* val, size_t r0, size_t r1,
                    const double* x, double* y);
void symmetricRows4(const int32_t* outer, const int32_t* inner, const double* val, size_t r0, size_t r1,
                    const double* x, double* y);

/// The two triangular sweeps L y = t, then L^T z = y, in place on @a t (4 doubles per row),
/// L by compressed columns with the diagonal first in each column.
void triangularSweeps4(int32_t n, const int32_t* outer, const int32_t* inner, const float* val, double* t);
void triangularSweeps4(int32_t n, const int32_t* outer, const int32_t* inner, const double* val, double* t);

} // namespace kernels
} // namespace fit
} // namespace tsvdb
