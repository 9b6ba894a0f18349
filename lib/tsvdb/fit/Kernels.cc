// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/Kernels.h>

#include <tsvdb/Exception.h>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define TSVDB_KERNELS_AVX 1
#endif

namespace tsvdb {
namespace fit {
namespace kernels {

#if TSVDB_KERNELS_AVX

bool haveAvx()
{
    static const bool avx = __builtin_cpu_supports("avx");
    return avx;
}

namespace {

inline double toDouble(float v) { return double(v); }
inline double toDouble(double v) { return v; }

// target("avx") without "fma": the compiler cannot fuse a multiply and an add, so every lane
// rounds as the scalar code does.
template <typename V>
__attribute__((target("avx"))) void symmetricRowsAvx(const int32_t* outer, const int32_t* inner, const V* val,
                                                      size_t r0, size_t r1, const double* x, double* y)
{
    for (size_t r = r0; r < r1; ++r) {
        const __m256d xr = _mm256_loadu_pd(x + r * 4);
        __m256d acc = _mm256_setzero_pd();
        const int32_t last = outer[r + 1] - 1; // the diagonal
        for (int32_t k = outer[r]; k < last; ++k) {
            const __m256d v = _mm256_set1_pd(toDouble(val[k]));
            const size_t c = size_t(inner[k]) * 4;
            acc = _mm256_add_pd(acc, _mm256_mul_pd(v, _mm256_loadu_pd(x + c)));
            _mm256_storeu_pd(y + c, _mm256_add_pd(_mm256_loadu_pd(y + c), _mm256_mul_pd(v, xr)));
        }
        acc = _mm256_add_pd(acc, _mm256_mul_pd(_mm256_set1_pd(toDouble(val[last])), xr));
        _mm256_storeu_pd(y + r * 4, _mm256_add_pd(_mm256_loadu_pd(y + r * 4), acc));
    }
}

template <typename V>
__attribute__((target("avx"))) void sweepsAvx(int32_t n, const int32_t* outer, const int32_t* inner, const V* val,
                                               double* t)
{
    for (int32_t j = 0; j < n; ++j) {
        double* tj = t + size_t(j) * 4;
        const __m256d yj = _mm256_div_pd(_mm256_loadu_pd(tj), _mm256_set1_pd(toDouble(val[outer[j]])));
        _mm256_storeu_pd(tj, yj);
        for (int32_t k = outer[j] + 1; k < outer[j + 1]; ++k) {
            double* ti = t + size_t(inner[k]) * 4;
            const __m256d l = _mm256_set1_pd(toDouble(val[k]));
            _mm256_storeu_pd(ti, _mm256_sub_pd(_mm256_loadu_pd(ti), _mm256_mul_pd(yj, l)));
        }
    }
    for (int32_t j = n - 1; j >= 0; --j) {
        double* tj = t + size_t(j) * 4;
        __m256d acc = _mm256_loadu_pd(tj);
        for (int32_t k = outer[j] + 1; k < outer[j + 1]; ++k) {
            const __m256d l = _mm256_set1_pd(toDouble(val[k]));
            acc = _mm256_sub_pd(acc, _mm256_mul_pd(l, _mm256_loadu_pd(t + size_t(inner[k]) * 4)));
        }
        _mm256_storeu_pd(tj, _mm256_div_pd(acc, _mm256_set1_pd(toDouble(val[outer[j]]))));
    }
}

} // namespace

void symmetricRows4(const int32_t* outer, const int32_t* inner, const float* val, size_t r0, size_t r1,
                    const double* x, double* y)
{
    symmetricRowsAvx(outer, inner, val, r0, r1, x, y);
}
void symmetricRows4(const int32_t* outer, const int32_t* inner, const double* val, size_t r0, size_t r1,
                    const double* x, double* y)
{
    symmetricRowsAvx(outer, inner, val, r0, r1, x, y);
}
void triangularSweeps4(int32_t n, const int32_t* outer, const int32_t* inner, const float* val, double* t)
{
    sweepsAvx(n, outer, inner, val, t);
}
void triangularSweeps4(int32_t n, const int32_t* outer, const int32_t* inner, const double* val, double* t)
{
    sweepsAvx(n, outer, inner, val, t);
}

#else

bool haveAvx() { return false; }

namespace {
[[noreturn]] void unavailable() { throw ValueError("internal error: vector kernels called without AVX"); }
} // namespace

void symmetricRows4(const int32_t*, const int32_t*, const float*, size_t, size_t, const double*, double*)
{
    unavailable();
}
void symmetricRows4(const int32_t*, const int32_t*, const double*, size_t, size_t, const double*, double*)
{
    unavailable();
}
void triangularSweeps4(int32_t, const int32_t*, const int32_t*, const float*, double*) { unavailable(); }
void triangularSweeps4(int32_t, const int32_t*, const int32_t*, const double*, double*) { unavailable(); }

#endif

} // namespace kernels
} // namespace fit
} // namespace tsvdb
