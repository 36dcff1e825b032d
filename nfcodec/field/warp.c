/* A P-frame fit's warp of its reference grids by the motion it trains, and the warp's gradient
 * in the motion: see fused.py (moved_samples).
 *
 * Sample (i, j) of a level of h x w latents in an H x W frame moves by the motion read at it
 * (d_y, d_x: the motion grid read by Keys' kernel as a rendering of that level's size reads it)
 * to the position (i + d_y h / H, j + d_x w / W), clamped to [-1, h] x [-1, w], and takes the
 * 4 x 4 Keys sum of the level there, its indices clamped to the grid: what latent.warp gives,
 * where torch's operators made and read every intermediate. The forward pass also keeps each
 * value's derivatives in d_y and d_x, so that the backward pass is one product and the motion
 * reader's transpose. A grid row's samples go 64 at a time through stages over vectors of 8
 * samples (the reads of scattered samples by AVX2's gathers where the compiler targets it);
 * every sum runs in one fixed order.
 *
 * The readers of the motion are (4, rows of all levels) and (4, columns of all levels): tap k
 * of every row, then of every column, and their weights in the same layout.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__AVX2__)
#include <immintrin.h>
#endif

typedef float v8 __attribute__((vector_size(32)));
typedef float v4 __attribute__((vector_size(16)));
typedef int32_t i8 __attribute__((vector_size(32)));

#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
#define SHUFFLE2(a, b, ...) __builtin_shufflevector(a, b, __VA_ARGS__)
#else
#error "warp.c needs __builtin_shufflevector (GCC 12 or Clang)"
#endif

#define BLOCK 64 /* samples of a grid row at a time */

static inline v8 load8(const float *p) { v8 v; memcpy(&v, p, sizeof v); return v; }
static inline i8 load8i(const int32_t *p) { i8 v; memcpy(&v, p, sizeof v); return v; }
/* The first `count` (at most 8) of p's values, zeros after: a row's last vector, not read past its end. */
static inline v8 load8_part(const float *p, int count) { v8 v = {0}; memcpy(&v, p, sizeof(float) * count); return v; }
static inline i8 load8i_part(const int32_t *p, int count) { i8 v = {0}; memcpy(&v, p, sizeof(int32_t) * count); return v; }
static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }
static inline v8 splat(float x) { return (v8){x, x, x, x, x, x, x, x}; }
static inline i8 splati(int32_t x) { return (i8){x, x, x, x, x, x, x, x}; }
/* k clamped to [0, size - 1], lane by lane. */
static inline i8 clamp8(i8 k, int size) {
    i8 top = splati(size - 1);
    k &= ~(k < splati(0));
    i8 over = k > top;
    return (k & ~over) | (top & over);
}
/* base[index[t]] for each lane t. */
static inline v8 gather8(const float *base, i8 index) {
#if defined(__AVX2__)
    return (v8)_mm256_i32gather_ps(base, (__m256i)index, 4);
#else
    return (v8){base[index[0]], base[index[1]], base[index[2]], base[index[3]],
                base[index[4]], base[index[5]], base[index[6]], base[index[7]]};
#endif
}

/* For 8 samples (lanes t), the 4 values of grid row line[t] (row-major, w a row) from column
 * first[t] on, indices clamped: g[b][t] = that row's value at column first[t] + b. Where a lane's
 * 4 columns lie inside the row they are one load of 4, and the 8 loads are transposed. */
static inline void row_of_block(const float *grid, int w, i8 line, i8 first, v8 *g) {
    v4 rows[8];
    for (int t = 0; t < 8; t++) {
        const float *p = grid + (size_t)line[t] * w;
        int c = first[t];
        if (c >= 0 && c + 3 < w) {
            memcpy(&rows[t], p + c, sizeof(v4));
        } else {
            for (int b = 0; b < 4; b++) rows[t][b] = p[c + b < 0 ? 0 : c + b >= w ? w - 1 : c + b];
        }
    }
    v8 x0 = SHUFFLE2(rows[0], rows[4], 0, 1, 2, 3, 4, 5, 6, 7), x1 = SHUFFLE2(rows[1], rows[5], 0, 1, 2, 3, 4, 5, 6, 7);
    v8 x2 = SHUFFLE2(rows[2], rows[6], 0, 1, 2, 3, 4, 5, 6, 7), x3 = SHUFFLE2(rows[3], rows[7], 0, 1, 2, 3, 4, 5, 6, 7);
    v8 t0 = SHUFFLE2(x0, x1, 0, 8, 1, 9, 4, 12, 5, 13), t1 = SHUFFLE2(x0, x1, 2, 10, 3, 11, 6, 14, 7, 15);
    v8 t2 = SHUFFLE2(x2, x3, 0, 8, 1, 9, 4, 12, 5, 13), t3 = SHUFFLE2(x2, x3, 2, 10, 3, 11, 6, 14, 7, 15);
    g[0] = SHUFFLE2(t0, t2, 0, 1, 8, 9, 4, 5, 12, 13), g[1] = SHUFFLE2(t0, t2, 2, 3, 10, 11, 6, 7, 14, 15);
    g[2] = SHUFFLE2(t1, t3, 0, 1, 8, 9, 4, 5, 12, 13), g[3] = SHUFFLE2(t1, t3, 2, 3, 10, 11, 6, 7, 14, 15);
}

/* The motion (2 planes of m x n) read along y at one grid row: rowmix[c * n + k] = the sum over
 * the row's 4 taps (taps[a * pitch], weights likewise) of weight times motion[c][tap][k]. */
static void motion_row(const float *motion, int m, int n, const int32_t *taps, const float *weights, size_t pitch,
                       float *rowmix) {
    for (int c = 0; c < 2; c++)
        for (int k = 0; k < n; k++) {
            const float *plane = motion + (size_t)c * m * n + k;
            float acc = weights[0] * plane[(size_t)taps[0] * n];
            for (int a = 1; a < 4; a++) acc += weights[a * pitch] * plane[(size_t)taps[a * pitch] * n];
            rowmix[c * n + k] = acc;
        }
}

/* Keys' kernel as cubics in t: poly[p * 4 + k] is the coefficient of t^p in offset k's weight. */
typedef struct { v8 c[4][4], d[3][4]; } Kernel;  /* c: of the weights; d: of their derivatives */

static inline void weights8(const Kernel *K, v8 t, v8 *w, v8 *s) {
    for (int k = 0; k < 4; k++) {
        w[k] = ((K->c[3][k] * t + K->c[2][k]) * t + K->c[1][k]) * t + K->c[0][k];
        s[k] = (K->d[2][k] * t + K->d[1][k]) * t + K->d[0][k];
    }
}

/* One grid row of the warp: its `w` samples moved, `values` written, and where slopes is not
 * NULL their derivatives in d_y (slopes[0 .. w)) and d_x (slopes[stride ..]). The motion's
 * reader along x is x_taps and x_weights (tap k of this level's column j at [k * pitch + j]). */
static void warp_row(const float *grid, int h, int w, int row, float scale_y, float scale_x, const float *rowmix, int n,
                     const int32_t *x_taps, const float *x_weights, size_t pitch, const Kernel *K, float *values,
                     float *slopes, size_t stride) {
    float low_y = -1.0f - row, high_y = (float)(h - row);
    for (int j0 = 0; j0 < w; j0 += BLOCK) {
        int nb = w - j0 < BLOCK ? w - j0 : BLOCK;
        float oy[BLOCK], ox[BLOCK], ty[BLOCK], tx[BLOCK], my[BLOCK], mx[BLOCK];
        int32_t cy[BLOCK] = {0}, cx[BLOCK] = {0};
        for (int j = 0; j < BLOCK; j += 8) {  /* the motion at the samples, in samples of this level */
            v8 dy = splat(0.0f), dx = splat(0.0f);
            int lanes = nb - j < 8 ? nb - j : 8;
            for (int b = 0; lanes > 0 && b < 4; b++) {
                size_t at = b * pitch + j0 + j;
                i8 tap = lanes == 8 ? load8i(x_taps + at) : load8i_part(x_taps + at, lanes);
                v8 q = lanes == 8 ? load8(x_weights + at) : load8_part(x_weights + at, lanes);
                dy += q * gather8(rowmix, tap), dx += q * gather8(rowmix + n, tap);
            }
            store8(oy + j, dy * splat(scale_y)), store8(ox + j, dx * splat(scale_x));
        }
        /* The position (row + o_y, j + o_x) is clamped and floored by its offsets o from the sample's
         * own row and column, integers, in binary32: for offsets of a few samples the fractions are
         * within an ulp or two of latent.warp's, made in binary64. A NaN offset reads at -1 with NaN
         * weights. */
        for (int j = 0; j < nb; j++) {
            float y = oy[j], x = ox[j], low_x = -1.0f - (j0 + j), high_x = (float)(w - j0 - j);
            my[j] = (float)((y >= low_y) & (y <= high_y)) * scale_y;
            mx[j] = (float)((x >= low_x) & (x <= high_x)) * scale_x;
            y = y < low_y ? low_y : y, x = x < low_x ? low_x : x;
            y = y > high_y ? high_y : y, x = x > high_x ? high_x : x;
            int32_t iy = (int32_t)(y == y ? y : low_y), ix = (int32_t)(x == x ? x : low_x);
            iy -= (float)iy > y, ix -= (float)ix > x;  /* floor: the offsets are clamped, so they fit */
            ty[j] = y - (float)iy, tx[j] = x - (float)ix;
            cy[j] = row + iy - 1, cx[j] = j0 + j + ix - 1;
        }
        for (int j = nb; j < BLOCK; j++) ty[j] = tx[j] = my[j] = mx[j] = 0.0f;
        float value[BLOCK], slope_y[BLOCK], slope_x[BLOCK];
        for (int j = 0; j < nb; j += 8) {  /* the 4 x 4 sums */
            v8 wy[4], sy[4], wx[4], sx[4];
            weights8(K, load8(ty + j), wy, sy);
            weights8(K, load8(tx + j), wx, sx);
            i8 first_y = load8i(cy + j), first_x = load8i(cx + j);
            v8 sum = splat(0.0f), along_y = splat(0.0f), along_x = splat(0.0f);
            for (int a = 0; a < 4; a++) {
                v8 g[4];
                row_of_block(grid, w, clamp8(first_y + splati(a), h), first_x, g);
                v8 read = wx[0] * g[0], slope = sx[0] * g[0];
                for (int b = 1; b < 4; b++) read += wx[b] * g[b], slope += sx[b] * g[b];
                sum += wy[a] * read, along_y += sy[a] * read, along_x += wy[a] * slope;
            }
            store8(value + j, sum);
            store8(slope_y + j, along_y * load8(my + j)), store8(slope_x + j, along_x * load8(mx + j));
        }
        memcpy(values + j0, value, sizeof(float) * nb);
        if (slopes) {
            memcpy(slopes + j0, slope_y, sizeof(float) * nb);
            memcpy(slopes + stride + j0, slope_x, sizeof(float) * nb);
        }
    }
}

/* Where the samples of levels `first` .. levels - 1 start among all levels' laid end to end (grid 0
 * at `count` rows), where their readers' rows and columns start (*y_at, *x_at), and the counts of
 * all samples (*samples), rows (*rows) and columns (*columns). */
static size_t level_start(int first, int levels, const int *heights, const int *widths, int count, size_t *y_at,
                          size_t *x_at, size_t *samples, size_t *rows, size_t *columns) {
    size_t start = 0;
    *y_at = *x_at = *samples = *rows = *columns = 0;
    for (int l = 0; l < levels; l++) {
        size_t here = (size_t)(l == 0 ? count : heights[l]) * widths[l];
        if (l < first) start += here, *y_at += heights[l], *x_at += widths[l];
        *samples += here, *rows += heights[l], *columns += widths[l];
    }
    return start;
}

/* The grids (grid l: heights[l] x widths[l]) of an H x W frame moved by `motion` (dy then dx,
 * each m x n, in pixels). The samples are laid end to end: grid 0's rows finest_rows[0 .. count),
 * then every sample of grids 1 .. levels - 1, row-major. y_taps and y_weights hold each grid row's
 * 4 taps into the motion's m rows and their weights (Keys' kernel as a rendering of heights[l]
 * rows reads m samples), x_taps and x_weights each grid column's into its n columns, in the
 * layout the top of this file says. poly is Keys' kernel of the warp (4 powers x 4 offsets).
 * Writes the samples of levels first .. last - 1 into `values` and, where slopes is not NULL,
 * each one's derivative in d_y then in d_x (2 x all samples), so that calls on different levels
 * can run at once. Returns 0, or -1 where it could not allocate its row buffer. */
int nf_warp(int levels, int first, int last, const float *const *grids, const int *heights, const int *widths,
            int height, int width, const float *motion, int m, int n, const int32_t *y_taps, const float *y_weights,
            const int32_t *x_taps, const float *x_weights, const float *poly, int count, const int64_t *finest_rows,
            float *values, float *slopes) {
    size_t y_at, x_at, samples, rows_all, columns_all;
    size_t out = level_start(first, levels, heights, widths, count, &y_at, &x_at, &samples, &rows_all, &columns_all);
    float *rowmix = malloc(sizeof(float) * 2 * (size_t)n);
    if (!rowmix) return -1;
    Kernel K;
    for (int k = 0; k < 4; k++) {
        for (int p = 0; p < 4; p++) K.c[p][k] = splat(poly[4 * p + k]);
        for (int p = 0; p < 3; p++) K.d[p][k] = splat((float)(p + 1) * poly[4 * (p + 1) + k]);
    }
    for (int l = first; l < last; l++) {
        int h = heights[l], w = widths[l], rows = l == 0 ? count : h;
        float scale_y = (float)((double)h / height), scale_x = (float)((double)w / width);
        for (int r = 0; r < rows; r++) {
            int row = l == 0 ? (int)finest_rows[r] : r;
            motion_row(motion, m, n, y_taps + y_at + row, y_weights + y_at + row, rows_all, rowmix);
            warp_row(grids[l], h, w, row, scale_y, scale_x, rowmix, n, x_taps + x_at, x_weights + x_at, columns_all, &K,
                     values + out, slopes ? slopes + out : NULL, samples);
            out += w;
        }
        y_at += h;
        x_at += w;
    }
    free(rowmix);
    return 0;
}

/* The gradient in the motion (added into g_motion, 2 x m x n) of the samples of levels first ..
 * last - 1 whose gradient is `grad` (all samples, as nf_warp lays them), from the slopes nf_warp
 * wrote: each sample's grad times its slopes, read back through the motion's reader along x,
 * then along y (the arguments as nf_warp's). Returns 0, or -1 where it could not allocate its row buffer. */
int nf_warp_gradient(int levels, int first, int last, const int *heights, const int *widths, int m, int n,
                     const int32_t *y_taps, const float *y_weights, const int32_t *x_taps, const float *x_weights,
                     int count, const int64_t *finest_rows, const float *grad, const float *slopes, float *g_motion) {
    size_t y_at, x_at, samples, rows_all, columns_all;
    size_t at = level_start(first, levels, heights, widths, count, &y_at, &x_at, &samples, &rows_all, &columns_all);
    float *rowmix = malloc(sizeof(float) * 2 * (size_t)n);
    if (!rowmix) return -1;
    for (int l = first; l < last; l++) {
        int h = heights[l], w = widths[l], rows = l == 0 ? count : h;
        for (int r = 0; r < rows; r++) {
            int row = l == 0 ? (int)finest_rows[r] : r;
            memset(rowmix, 0, sizeof(float) * 2 * (size_t)n);
            for (int j = 0; j < w; j++, at++) {
                float gy = grad[at] * slopes[at], gx = grad[at] * slopes[samples + at];
                for (int b = 0; b < 4; b++) {
                    int32_t tap = x_taps[b * columns_all + x_at + j];
                    float q = x_weights[b * columns_all + x_at + j];
                    rowmix[tap] += q * gy, rowmix[n + tap] += q * gx;
                }
            }
            for (int c = 0; c < 2; c++)
                for (int a = 0; a < 4; a++) {
                    float q = y_weights[a * rows_all + y_at + row];
                    float *plane = g_motion + (size_t)c * m * n + (size_t)y_taps[a * rows_all + y_at + row] * n;
                    for (int k = 0; k < n; k++) plane[k] += q * rowmix[c * n + k];
                }
        }
        y_at += h;
        x_at += w;
    }
    free(rowmix);
    return 0;
}
