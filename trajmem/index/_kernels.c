/* One kernel the canonical re-score needs and neither numpy nor torch has: gathered float32
 * rows times float64 queries, products and sums in float64, without a widened copy of the rows.
 *
 *   out[i * nq + j] = sum_t (double) keys[rows[i] * d + t] * q[j * d + t]
 *
 * A float32 times a float32 value is exact in float64, so every order of summation lands within
 * d * 2^-53 * sum|k_t q_t| of the exact inner product; trajmem.index.canonical rounds that to
 * float32 exactly (correctly_rounded), so this order and numpy's give the same scores.
 * Called through ctypes (which releases the GIL); the module itself exports no Python functions.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define TRAJMEM_X86 1
#endif

#define GROUP 4 /* queries per pass over a row: 8 accumulators, the row chunk in registers */

static void dot64_scalar(const float *keys, int64_t d, const int64_t *rows, int64_t n,
                         const double *q, int64_t nq, double *out)
{
    for (int64_t i = 0; i < n; i++) {
        const float *k = keys + rows[i] * d;
        for (int64_t j = 0; j < nq; j++) {
            const double *qq = q + j * d;
            double s[4] = {0.0, 0.0, 0.0, 0.0};
            int64_t t = 0;
            for (; t + 4 <= d; t += 4)
                for (int l = 0; l < 4; l++) s[l] += (double)k[t + l] * qq[t + l];
            for (; t < d; t++) s[0] += (double)k[t] * qq[t];
            out[i * nq + j] = (s[0] + s[1]) + (s[2] + s[3]);
        }
    }
}

#ifdef TRAJMEM_X86
__attribute__((target("avx512f"))) static void dot64_avx512(const float *keys, int64_t d,
                                                             const int64_t *rows, int64_t n,
                                                             const double *q, int64_t nq, double *out)
{
    for (int64_t i = 0; i < n; i++) {
        const float *k = keys + rows[i] * d;
        if (i + 1 < n) { /* the next row's first lines: the hardware prefetcher takes it from there */
            const char *next = (const char *)(keys + rows[i + 1] * d);
            for (int c = 0; c < 512; c += 64) _mm_prefetch(next + c, _MM_HINT_T0);
        }
        for (int64_t j0 = 0; j0 < nq; j0 += GROUP) {
            int m = (int)(nq - j0 < GROUP ? nq - j0 : GROUP);
            __m512d a0[GROUP], a1[GROUP];
            for (int j = 0; j < GROUP; j++) {
                a0[j] = _mm512_setzero_pd();
                a1[j] = _mm512_setzero_pd();
            }
            int64_t t = 0;
            for (; t + 16 <= d; t += 16) {
                __m512d lo = _mm512_cvtps_pd(_mm256_loadu_ps(k + t));
                __m512d hi = _mm512_cvtps_pd(_mm256_loadu_ps(k + t + 8));
                for (int j = 0; j < m; j++) {
                    const double *qq = q + (j0 + j) * d + t;
                    a0[j] = _mm512_fmadd_pd(lo, _mm512_loadu_pd(qq), a0[j]);
                    a1[j] = _mm512_fmadd_pd(hi, _mm512_loadu_pd(qq + 8), a1[j]);
                }
            }
            for (int j = 0; j < m; j++) {
                const double *qq = q + (j0 + j) * d;
                double s = _mm512_reduce_add_pd(_mm512_add_pd(a0[j], a1[j]));
                for (int64_t u = t; u < d; u++) s += (double)k[u] * qq[u];
                out[i * nq + j0 + j] = s;
            }
        }
    }
}

__attribute__((target("avx2,fma"))) static void dot64_avx2(const float *keys, int64_t d,
                                                            const int64_t *rows, int64_t n,
                                                            const double *q, int64_t nq, double *out)
{
    for (int64_t i = 0; i < n; i++) {
        const float *k = keys + rows[i] * d;
        if (i + 1 < n) { /* as the AVX-512 path: the next row's first lines, then the prefetcher */
            const char *next = (const char *)(keys + rows[i + 1] * d);
            for (int c = 0; c < 512; c += 64) _mm_prefetch(next + c, _MM_HINT_T0);
        }
        for (int64_t j0 = 0; j0 < nq; j0 += GROUP) {
            int m = (int)(nq - j0 < GROUP ? nq - j0 : GROUP);
            __m256d a0[GROUP], a1[GROUP];
            for (int j = 0; j < GROUP; j++) {
                a0[j] = _mm256_setzero_pd();
                a1[j] = _mm256_setzero_pd();
            }
            int64_t t = 0;
            for (; t + 8 <= d; t += 8) {
                __m256d lo = _mm256_cvtps_pd(_mm_loadu_ps(k + t));
                __m256d hi = _mm256_cvtps_pd(_mm_loadu_ps(k + t + 4));
                for (int j = 0; j < m; j++) {
                    const double *qq = q + (j0 + j) * d + t;
                    a0[j] = _mm256_fmadd_pd(lo, _mm256_loadu_pd(qq), a0[j]);
                    a1[j] = _mm256_fmadd_pd(hi, _mm256_loadu_pd(qq + 4), a1[j]);
                }
            }
            for (int j = 0; j < m; j++) {
                const double *qq = q + (j0 + j) * d;
                double lanes[4];
                _mm256_storeu_pd(lanes, _mm256_add_pd(a0[j], a1[j]));
                double s = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
                for (int64_t u = t; u < d; u++) s += (double)k[u] * qq[u];
                out[i * nq + j0 + j] = s;
            }
        }
    }
}

/* The AVX-512 form of dot64_avx2_one below: one query against its own rows, eight rows at a
 * time (eight gathers in flight), the rest one by one. */
__attribute__((target("avx512f"))) static void dot64_avx512_one(const float *keys, int64_t d,
                                                                  const int64_t *rows, int64_t n,
                                                                  const double *q, double *out)
{
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const float *k[8];
        __m512d a[8];
        for (int r = 0; r < 8; r++) {
            k[r] = keys + rows[i + r] * d;
            a[r] = _mm512_setzero_pd();
        }
        if (i + 16 <= n) { /* the next eight rows' first lines */
            for (int r = 0; r < 8; r++) {
                const char *next = (const char *)(keys + rows[i + 8 + r] * d);
                _mm_prefetch(next, _MM_HINT_T0);
                _mm_prefetch(next + 64, _MM_HINT_T0);
            }
        }
        int64_t t = 0;
        for (; t + 8 <= d; t += 8) {
            __m512d qq = _mm512_loadu_pd(q + t);
            for (int r = 0; r < 8; r++)
                a[r] = _mm512_fmadd_pd(_mm512_cvtps_pd(_mm256_loadu_ps(k[r] + t)), qq, a[r]);
        }
        for (int r = 0; r < 8; r++) {
            double s = _mm512_reduce_add_pd(a[r]);
            for (int64_t u = t; u < d; u++) s += (double)k[r][u] * q[u];
            out[i + r] = s;
        }
    }
    if (i < n)
        dot64_avx512(keys, d, rows + i, n - i, q, 1, out + i);
}

/* One query against its own rows, eight rows at a time: eight independent gathers in flight
 * keep more of the memory's bandwidth busy than one row and a prefetch of the next (6.0 against
 * 8.3 ms for 64 queries x 300 rows of 1,024 dims from 800 MB, AVX2 EPYC); the rest one by one,
 * four accumulators each. */
__attribute__((target("avx2,fma"))) static void dot64_avx2_one(const float *keys, int64_t d,
                                                                const int64_t *rows, int64_t n,
                                                                const double *q, double *out)
{
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const float *k[8];
        __m256d a[8];
        for (int r = 0; r < 8; r++) {
            k[r] = keys + rows[i + r] * d;
            a[r] = _mm256_setzero_pd();
        }
        int64_t t = 0;
        for (; t + 4 <= d; t += 4) {
            __m256d qq = _mm256_loadu_pd(q + t);
            for (int r = 0; r < 8; r++)
                a[r] = _mm256_fmadd_pd(_mm256_cvtps_pd(_mm_loadu_ps(k[r] + t)), qq, a[r]);
        }
        for (int r = 0; r < 8; r++) {
            double lanes[4];
            _mm256_storeu_pd(lanes, a[r]);
            double s = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
            for (int64_t u = t; u < d; u++) s += (double)k[r][u] * q[u];
            out[i + r] = s;
        }
    }
    for (; i < n; i++) {
        const float *k = keys + rows[i] * d;
        __m256d a0 = _mm256_setzero_pd(), a1 = a0, a2 = a0, a3 = a0;
        int64_t t = 0;
        for (; t + 16 <= d; t += 16) {
            a0 = _mm256_fmadd_pd(_mm256_cvtps_pd(_mm_loadu_ps(k + t)), _mm256_loadu_pd(q + t), a0);
            a1 = _mm256_fmadd_pd(_mm256_cvtps_pd(_mm_loadu_ps(k + t + 4)), _mm256_loadu_pd(q + t + 4), a1);
            a2 = _mm256_fmadd_pd(_mm256_cvtps_pd(_mm_loadu_ps(k + t + 8)), _mm256_loadu_pd(q + t + 8), a2);
            a3 = _mm256_fmadd_pd(_mm256_cvtps_pd(_mm_loadu_ps(k + t + 12)), _mm256_loadu_pd(q + t + 12), a3);
        }
        double lanes[4];
        _mm256_storeu_pd(lanes, _mm256_add_pd(_mm256_add_pd(a0, a1), _mm256_add_pd(a2, a3)));
        double s = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
        for (; t < d; t++) s += (double)k[t] * q[t];
        out[i] = s;
    }
}
#endif

/* The entry point ctypes calls. Returns which path ran: 2 AVX-512, 1 AVX2, 0 portable C. */
int trajmem_gather_dot64(const float *keys, int64_t d, const int64_t *rows, int64_t n,
                         const double *q, int64_t nq, double *out)
{
#ifdef TRAJMEM_X86
    if (__builtin_cpu_supports("avx512f")) {
        dot64_avx512(keys, d, rows, n, q, nq, out);
        return 2;
    }
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
        dot64_avx2(keys, d, rows, n, q, nq, out);
        return 1;
    }
#endif
    dot64_scalar(keys, d, rows, n, q, nq, out);
    return 0;
}

/* Each query against its own rows: out[j * m + i] = keys[rows[j * m + i]] . q[j] for nq queries
 * of m rows each (the shortlists of a batch as one matrix). Returns the path, as above. */
int trajmem_gather_dot64_each(const float *keys, int64_t d, const int64_t *rows, int64_t nq,
                              int64_t m, const double *q, double *out)
{
    int path = 0;
    for (int64_t j = 0; j < nq; j++) {
#ifdef TRAJMEM_X86
        if (__builtin_cpu_supports("avx512f")) {
            dot64_avx512_one(keys, d, rows + j * m, m, q + j * d, out + j * m);
            path = 2;
            continue;
        }
        if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
            dot64_avx2_one(keys, d, rows + j * m, m, q + j * d, out + j * m);
            path = 1;
            continue;
        }
#endif
        dot64_scalar(keys, d, rows + j * m, m, q + j * d, 1, out + j * m);
    }
    return path;
}

/* The float32 rounding of n float64 sums s64 (nq rows of m), and which of them lie so close to a
 * float32 rounding midpoint that only their exact sum can decide: near[i] = 1 where
 * (float)(s - eps) != (float)(s + eps), eps[j] the error bound of row j's sums (the caller's:
 * trajmem.index.rounding.correctly_rounded_each). Returns how many are near. */
int64_t trajmem_round_each(const double *s64, int64_t nq, int64_t m, const double *eps, float *s32,
                           unsigned char *near)
{
    int64_t count = 0;
    for (int64_t j = 0; j < nq; j++) {
        const double e = eps[j];
        for (int64_t i = 0; i < m; i++) {
            const double s = s64[j * m + i];
            s32[j * m + i] = (float)s;
            const unsigned char z = (float)(s - e) != (float)(s + e);
            near[j * m + i] = z;
            count += z;
        }
    }
    return count;
}

static struct PyModuleDef kernels_module = {PyModuleDef_HEAD_INIT, "_kernels",
                                            "C kernels of trajmem.index (called through ctypes).", -1,
                                            NULL};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&kernels_module); }
