/* The float32 layers' matrix products of the networks' kernels (selfdist.c, envnet.c):
 * portable loops, AVX2 + FMA ones and AVX-512 ones, each compiled for its target only
 * (`simd_for` says which may run: what the CPU and OS have, common.h).
 *
 *   dense_c / _avx2 / _avx512:           out (rows, n) += x (rows, n_in) @ W (n_in, n)
 *   dense_back_c / _avx2 / _avx512:      out (rows, n_in) = g (rows, n) @ W^T for W (n_in, n)
 * The SIMD loops take rows a multiple of ROWS and n a multiple of 8, and contract the products
 * and sums to FMAs (the portable loops do not: -ffp-contract=off under -std=c11); each row's
 * sums run in one order, whichever rows are beside it, and the AVX-512 loops' order is the AVX2
 * loops' (so their numbers are the same, bit for bit: 16 columns a register instead of 8 in the
 * forward product; in the backward one the two 8-lane partial sums of AVX2 are one register's
 * halves). */
#ifndef GMS_DENSE_H
#define GMS_DENSE_H

#include <stddef.h>

#include "common.h"

#define ROWS 4  /* rows per block of the AVX2 loops */
#define LANES 8 /* partial sums of a portable dot product */

/* out (rows, n) += x (rows, n_in) @ W (n_in, n) (out holds the bias). */
static void dense_c(const float *x, size_t rows, size_t n_in, const float *W, size_t n,
                    float *out) {
    for (size_t p = 0; p < rows; p++)
        for (size_t i = 0; i < n_in; i++) {
            const float xi = x[p * n_in + i], *w = W + i * n;
            float *o = out + p * n;
            for (size_t j = 0; j < n; j++) o[j] += xi * w[j];
        }
}

/* out (rows, n_in) = g (rows, n) @ W^T for W (n_in, n): the backward pass of `dense_c`, each
 * entry the dot product of a row of W with a row of g, in LANES partial sums. */
static void dense_back_c(const float *g, size_t rows, size_t n, const float *W, size_t n_in,
                         float *out) {
    for (size_t p = 0; p < rows; p++)
        for (size_t a = 0; a < n_in; a++) {
            const float *w = W + a * n, *gp = g + p * n;
            float part[LANES] = {0.0f};
            size_t j = 0;
            for (; j + LANES <= n; j += LANES)
                for (int l = 0; l < LANES; l++) part[l] += w[j + l] * gp[j + l];
            for (; j < n; j++) part[0] += w[j] * gp[j];
            float sum = 0.0f;
            for (int l = 0; l < LANES; l++) sum += part[l];
            out[p * n_in + a] = sum;
        }
}

#ifdef HAVE_AVX2
/* `dense_c` on a ROWS x 8 nv block (nv = 1, 2 or 3 registers of columns, a constant at each
 * call): the sums stay in registers over the n_in inputs (12 independent FMA chains for nv = 3,
 * which with the weights and a broadcast take the 16 registers: ~10 % faster than 2 at 256
 * wide), each weight row loaded once for the ROWS rows. */
AVX2 static inline __attribute__((always_inline)) void dense_block_avx2(
    const float *x, size_t n_in, const float *W, size_t n, float *out, int nv) {
    __m256 acc[ROWS][3];
    for (int r = 0; r < ROWS; r++)
        for (int v = 0; v < nv; v++) acc[r][v] = _mm256_loadu_ps(out + r * n + 8 * v);
    for (size_t i = 0; i < n_in; i++) {
        __m256 w[3];
        for (int v = 0; v < nv; v++) w[v] = _mm256_loadu_ps(W + i * n + 8 * v);
        for (int r = 0; r < ROWS; r++) {
            const __m256 xr = _mm256_broadcast_ss(x + r * n_in + i);
            for (int v = 0; v < nv; v++) acc[r][v] = _mm256_fmadd_ps(xr, w[v], acc[r][v]);
        }
    }
    for (int r = 0; r < ROWS; r++)
        for (int v = 0; v < nv; v++) _mm256_storeu_ps(out + r * n + 8 * v, acc[r][v]);
}

/* `dense_c` for rows a multiple of ROWS and n of 8, asking the caches meanwhile for the
 * `next_bytes` at `next` (the next layer's weights; none for 0), evenly over its blocks:
 * fetched while this layer computes, not when the next one first reads them. */
AVX2 static void dense_avx2(const float *x, size_t rows, size_t n_in, const float *W, size_t n,
                            float *out, const char *next, size_t next_bytes) {
    const size_t blocks = rows / ROWS * (n / 24 + (n % 24 != 0)); /* (n a multiple of 8) */
    const size_t lines = next ? (next_bytes + 63) / 64 : 0;
    const size_t per = blocks ? (lines + blocks - 1) / blocks : 0;
    const char *line = next, *end = next ? next + 64 * lines : next;
    for (size_t p = 0; p < rows; p += ROWS) {
        const float *xp = x + p * n_in;
        float *op = out + p * n;
        for (size_t j = 0; j < n;) { /* 24 columns a block, then 16 or 8 */
            const size_t left = n - j;
            if (left >= 24)
                dense_block_avx2(xp, n_in, W + j, n, op + j, 3), j += 24;
            else if (left >= 16)
                dense_block_avx2(xp, n_in, W + j, n, op + j, 2), j += 16;
            else
                dense_block_avx2(xp, n_in, W + j, n, op + j, 1), j += 8;
            for (size_t k = 0; k < per && line < end; k++, line += 64)
                __builtin_prefetch(line, 0, 2);
        }
    }
}

/* The sum of v's 8 lanes. */
AVX2 static inline float hsum_avx2(__m256 v) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

/* `dense_back_c` for rows a multiple of ROWS and n of 8: ROWS rows at a time, each weight row
 * loaded once for them, two registers of partial sums per row (16 columns a step) to hide the
 * FMA latency. */
AVX2 static void dense_back_avx2(const float *g, size_t rows, size_t n, const float *W,
                                 size_t n_in, float *out) {
    for (size_t p = 0; p < rows; p += ROWS)
        for (size_t a = 0; a < n_in; a++) {
            const float *w = W + a * n, *gp = g + p * n;
            __m256 part[ROWS][2];
            for (int r = 0; r < ROWS; r++) part[r][0] = part[r][1] = _mm256_setzero_ps();
            size_t j = 0;
            for (; j + 16 <= n; j += 16) {
                const __m256 w0 = _mm256_loadu_ps(w + j), w1 = _mm256_loadu_ps(w + j + 8);
                for (int r = 0; r < ROWS; r++) {
                    part[r][0] = _mm256_fmadd_ps(w0, _mm256_loadu_ps(gp + r * n + j), part[r][0]);
                    part[r][1] =
                        _mm256_fmadd_ps(w1, _mm256_loadu_ps(gp + r * n + j + 8), part[r][1]);
                }
            }
            if (j < n) {
                const __m256 w0 = _mm256_loadu_ps(w + j);
                for (int r = 0; r < ROWS; r++)
                    part[r][0] = _mm256_fmadd_ps(w0, _mm256_loadu_ps(gp + r * n + j), part[r][0]);
            }
            for (int r = 0; r < ROWS; r++)
                out[(p + r) * n_in + a] = hsum_avx2(_mm256_add_ps(part[r][0], part[r][1]));
        }
}

/* `dense_c` on a ROWS x 16 nv block (nv = 1 to 4 registers of columns, a constant at each
 * call): as `dense_block_avx2`, 16 columns a register (up to 16 sums in registers of the 32). */
AVX512 static inline __attribute__((always_inline)) void dense_block_avx512(
    const float *x, size_t n_in, const float *W, size_t n, float *out, int nv) {
    __m512 acc[ROWS][4];
    for (int r = 0; r < ROWS; r++)
        for (int v = 0; v < nv; v++) acc[r][v] = _mm512_loadu_ps(out + r * n + 16 * v);
    for (size_t i = 0; i < n_in; i++) {
        __m512 w[4];
        for (int v = 0; v < nv; v++) w[v] = _mm512_loadu_ps(W + i * n + 16 * v);
        for (int r = 0; r < ROWS; r++) {
            const __m512 xr = _mm512_set1_ps(x[r * n_in + i]);
            for (int v = 0; v < nv; v++) acc[r][v] = _mm512_fmadd_ps(xr, w[v], acc[r][v]);
        }
    }
    for (int r = 0; r < ROWS; r++)
        for (int v = 0; v < nv; v++) _mm512_storeu_ps(out + r * n + 16 * v, acc[r][v]);
}

/* `dense_avx2` in AVX-512: 64 columns a block, then 48, 32, 16 or (AVX2) 8. */
AVX512 static void dense_avx512(const float *x, size_t rows, size_t n_in, const float *W,
                                size_t n, float *out, const char *next, size_t next_bytes) {
    const size_t blocks = rows / ROWS * (n / 64 + (n % 64 != 0)); /* (n a multiple of 8) */
    const size_t lines = next ? (next_bytes + 63) / 64 : 0;
    const size_t per = blocks ? (lines + blocks - 1) / blocks : 0;
    const char *line = next, *end = next ? next + 64 * lines : next;
    for (size_t p = 0; p < rows; p += ROWS) {
        const float *xp = x + p * n_in;
        float *op = out + p * n;
        for (size_t j = 0; j < n;) {
            const size_t left = n - j;
            if (left >= 64)
                dense_block_avx512(xp, n_in, W + j, n, op + j, 4), j += 64;
            else if (left >= 48)
                dense_block_avx512(xp, n_in, W + j, n, op + j, 3), j += 48;
            else if (left >= 32)
                dense_block_avx512(xp, n_in, W + j, n, op + j, 2), j += 32;
            else if (left >= 16)
                dense_block_avx512(xp, n_in, W + j, n, op + j, 1), j += 16;
            else
                dense_block_avx2(xp, n_in, W + j, n, op + j, 1), j += 8;
            for (size_t k = 0; k < per && line < end; k++, line += 64)
                __builtin_prefetch(line, 0, 2);
        }
    }
}

/* `dense_back_avx2` in AVX-512: one register of 16 partial sums a row (lanes 0-7 and 8-15 are
 * AVX2's two registers; a last 8 columns into lanes 0-7 only, as there), two entries (a, a + 1)
 * at a time for 8 independent FMA chains. */
AVX512 static void dense_back_avx512(const float *g, size_t rows, size_t n, const float *W,
                                     size_t n_in, float *out) {
    const __mmask16 low = 0x00FF;
    for (size_t p = 0; p < rows; p += ROWS)
        for (size_t a = 0; a < n_in; a += 2) {
            const int pair = a + 1 < n_in;
            const float *w = W + a * n, *w1 = pair ? w + n : w, *gp = g + p * n;
            __m512 part[ROWS][2];
            for (int r = 0; r < ROWS; r++) part[r][0] = part[r][1] = _mm512_setzero_ps();
            size_t j = 0;
            for (; j + 16 <= n; j += 16) {
                const __m512 w0 = _mm512_loadu_ps(w + j), w1v = _mm512_loadu_ps(w1 + j);
                for (int r = 0; r < ROWS; r++) {
                    const __m512 gr = _mm512_loadu_ps(gp + r * n + j);
                    part[r][0] = _mm512_fmadd_ps(w0, gr, part[r][0]);
                    part[r][1] = _mm512_fmadd_ps(w1v, gr, part[r][1]);
                }
            }
            if (j < n) {
                const __m512 w0 = _mm512_maskz_loadu_ps(low, w + j),
                             w1v = _mm512_maskz_loadu_ps(low, w1 + j);
                for (int r = 0; r < ROWS; r++) {
                    const __m512 gr = _mm512_maskz_loadu_ps(low, gp + r * n + j);
                    part[r][0] = _mm512_mask3_fmadd_ps(w0, gr, part[r][0], low);
                    part[r][1] = _mm512_mask3_fmadd_ps(w1v, gr, part[r][1], low);
                }
            }
            for (int r = 0; r < ROWS; r++)
                for (int e = 0; e < 1 + pair; e++) {
                    const __m512 s = part[r][e];
                    out[(p + r) * n_in + a + e] = hsum_avx2(_mm256_add_ps(
                        _mm512_castps512_ps256(s), _mm512_extractf32x8_ps(s, 1)));
                }
        }
}
#endif

/* Which loops run for width H (an ISA_* level of common.h): the AVX-512 or AVX2 ones where the
 * CPU and OS have them and H is a multiple of 8, else the portable ones. */
static int simd_for(size_t H) {
    if (H % 8 != 0) return ISA_PORTABLE;
    return cpu_avx512() ? ISA_AVX512 : cpu_avx2() ? ISA_AVX2 : ISA_PORTABLE;
}

/* out (rows, n) += x @ W by the loops of `simd` (`simd_for`; rows a multiple of ROWS and n of
 * 8 for the SIMD ones); the next_bytes at next (NULL: none) fetched into the caches meanwhile
 * (by the SIMD loops). */
static void dense_rows(const float *x, size_t rows, size_t n_in, const float *W, size_t n,
                       float *out, int simd, const void *next, size_t next_bytes) {
#ifdef HAVE_AVX2
    if (simd == ISA_AVX512) {
        dense_avx512(x, rows, n_in, W, n, out, next, next_bytes);
        return;
    }
    if (simd == ISA_AVX2) {
        dense_avx2(x, rows, n_in, W, n, out, next, next_bytes);
        return;
    }
#else
    (void)simd, (void)next, (void)next_bytes;
#endif
    dense_c(x, rows, n_in, W, n, out);
}

/* out (rows, n_in) = g @ W^T by the loops of `simd` (as `dense_rows`). */
static void dense_back_rows(const float *g, size_t rows, size_t n, const float *W, size_t n_in,
                            float *out, int simd) {
#ifdef HAVE_AVX2
    if (simd == ISA_AVX512) {
        dense_back_avx512(g, rows, n, W, n_in, out);
        return;
    }
    if (simd == ISA_AVX2) {
        dense_back_avx2(g, rows, n, W, n_in, out);
        return;
    }
#else
    (void)simd;
#endif
    dense_back_c(g, rows, n, W, n_in, out);
}

#endif
