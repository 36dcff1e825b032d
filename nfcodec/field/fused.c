/* The latent field's squared error and its gradient in one pass: see fused.py.
 *
 * A pixel row at a time: each coarse level read along y into a row, then in tiles of 64 pixels
 * each level's row read along x, the MLP, the squared error against the wanted colours, and back
 * through them to the gradients of the grids and of the layers. A tile's activations stay in the
 * core's cache; every sum runs in one fixed order, so a call gives the same bits every time. Vectors of 8 floats are GCC's and Clang's vector extensions: AVX where the compiler
 * targets it, pairs of SSE or NEON registers elsewhere.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef float v8 __attribute__((vector_size(32)));
typedef float v4 __attribute__((vector_size(16)));
typedef int32_t i8 __attribute__((vector_size(32)));

#define TILE 64              /* pixels of a row at a time */
#define NV (TILE / 8)        /* vectors of a tile */
#define TAPS 5               /* samples a read of factor f spans: j - 2 .. j + 2 */
#define PAD 2                /* samples repeated past each end of a padded row */

#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
#define SHUFFLE(v, ...) __builtin_shufflevector(v, v, __VA_ARGS__)
#else
#error "fused.c needs __builtin_shufflevector (GCC 12 or Clang)"
#endif

static inline v8 load8(const float *p) { v8 v; memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }
static inline v8 splat(float x) { return (v8){x, x, x, x, x, x, x, x}; }
static inline float hsum(v8 v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }
/* value where x > 0 or x is NaN, else 0: torch's ReLU and its gradient (threshold_backward) keep a NaN. */
static inline v8 where_positive(v8 value, v8 x) { return (v8)((i8)value & ~(x <= splat(0.0f))); }

/* y = W x + b over a tile, ReLU'd when asked; W is (out, in + 1), the bias last. */
static void layer_forward(const v8 *x, v8 *y, const float *W, int in, int out, int relu) {
    for (int o = 0; o < out; o++) {
        const float *w = W + o * (in + 1);
        v8 acc[NV];
        for (int j = 0; j < NV; j++) acc[j] = splat(w[in]);
        for (int i = 0; i < in; i++) {
            v8 wi = splat(w[i]);
            for (int j = 0; j < NV; j++) acc[j] += wi * x[i * NV + j];
        }
        for (int j = 0; j < NV; j++) y[o * NV + j] = relu ? where_positive(acc[j], acc[j]) : acc[j];
    }
}

/* dx = W^T dy (where x > 0 when x is a ReLU's output); dW += dy x^T and db += the sum of dy. */
static void layer_backward(const v8 *x, const v8 *dy, v8 *dx, const float *W, float *dW, int in, int out, int relu) {
    for (int i = 0; i < in; i++) {
        v8 acc[NV];
        for (int j = 0; j < NV; j++) acc[j] = splat(0.0f);
        for (int o = 0; o < out; o++) {
            v8 wo = splat(W[o * (in + 1) + i]);
            for (int j = 0; j < NV; j++) acc[j] += wo * dy[o * NV + j];
        }
        for (int j = 0; j < NV; j++) dx[i * NV + j] = relu ? where_positive(acc[j], x[i * NV + j]) : acc[j];
    }
    for (int o = 0; o < out; o++) {
        const v8 *d = dy + o * NV;
        float *dw = dW + o * (in + 1);
        for (int i = 0; i < in; i++) {
            v8 s = d[0] * x[i * NV];
            for (int j = 1; j < NV; j++) s += d[j] * x[i * NV + j];
            dw[i] += hsum(s);
        }
        v8 s = d[0];
        for (int j = 1; j < NV; j++) s += d[j];
        dw[in] += hsum(s);
    }
}

/* A level whose factor f (a power of two up to 64) divides the width: pixel x0 + t of a tile
 * (x0 a multiple of f) reads padded samples x0 / f + t / f + q, q < 5, weighted coef[q][t]. */
static void phased_read(const float *padded, int j0, int f, const float *coef, v8 *out) {
    for (int v = 0; v < NV; v++) {
        v8 acc = splat(0.0f);
        const float *at = padded + j0 + (v * 8) / f;
        for (int q = 0; q < TAPS; q++) {
            v8 m;
            if (f >= 8) m = splat(at[q]);
            else if (f == 4) { v8 raw = load8(at + q); m = SHUFFLE(raw, 0, 0, 0, 0, 1, 1, 1, 1); }
            else if (f == 2) { v8 raw = load8(at + q); m = SHUFFLE(raw, 0, 0, 1, 1, 2, 2, 3, 3); }
            else m = load8(at + q);
            acc += load8(coef + q * TILE + v * 8) * m;
        }
        out[v] = acc;
    }
}

static void phased_read_gradient(float *gpadded, int j0, int f, const float *coef, const v8 *d) {
    for (int q = 0; q < TAPS; q++) {
        if (f >= 8) {
            int per = f / 8 < NV ? f / 8 : NV;
            for (int v = 0; v < NV; v += per) {
                v8 s = load8(coef + q * TILE + v * 8) * d[v];
                for (int k = 1; k < per; k++) s += load8(coef + q * TILE + (v + k) * 8) * d[v + k];
                gpadded[j0 + (v * 8) / f + q] += hsum(s);
            }
            continue;
        }
        for (int v = 0; v < NV; v++) {
            v8 p = load8(coef + q * TILE + v * 8) * d[v];
            float *g = gpadded + j0 + (v * 8) / f + q;
            if (f == 4) {
                v8 a = p + SHUFFLE(p, 1, 0, 3, 2, 5, 4, 7, 6);
                a += SHUFFLE(a, 2, 3, 0, 1, 6, 7, 4, 5);
                g[0] += a[0];
                g[1] += a[4];
            } else if (f == 2) {
                v8 a = p + SHUFFLE(p, 1, 0, 3, 2, 5, 4, 7, 6);
                v4 pairs = __builtin_shufflevector(a, a, 0, 2, 4, 6), old;
                memcpy(&old, g, sizeof old);
                old += pairs;
                memcpy(g, &old, sizeof old);
            } else {
                store8(g, load8(g) + p);
            }
        }
    }
}

/* Any other level: each pixel's 4 taps (sample numbers, clamped) and weights. */
static void tapped_read(const float *row, const int32_t *taps, const float *weights, int nt, v8 *out) {
    float buf[TILE] = {0};
    for (int t = 0; t < nt; t++) {
        const int32_t *k = taps + 4 * t;
        const float *w = weights + 4 * t;
        buf[t] = ((w[0] * row[k[0]] + w[1] * row[k[1]]) + w[2] * row[k[2]]) + w[3] * row[k[3]];
    }
    for (int v = 0; v < NV; v++) out[v] = load8(buf + 8 * v);
}

static void tapped_read_gradient(float *grow, const int32_t *taps, const float *weights, int nt, const v8 *d) {
    float buf[TILE];
    for (int v = 0; v < NV; v++) store8(buf + 8 * v, d[v]);
    for (int t = 0; t < nt; t++) {
        const int32_t *k = taps + 4 * t;
        const float *w = weights + 4 * t;
        for (int i = 0; i < 4; i++) grow[k[i]] += w[i] * buf[t];
    }
}

/* row = sum over k < 4 of weights[k] * rows k of a grid `columns` wide (the read along y). */
static void read_along_y(const float *grid, int columns, const int32_t *taps, const float *weights, float *row) {
    const float *r0 = grid + (size_t)taps[0] * columns, *r1 = grid + (size_t)taps[1] * columns;
    const float *r2 = grid + (size_t)taps[2] * columns, *r3 = grid + (size_t)taps[3] * columns;
    v8 w0 = splat(weights[0]), w1 = splat(weights[1]), w2 = splat(weights[2]), w3 = splat(weights[3]);
    int i = 0;
    for (; i + 8 <= columns; i += 8)
        store8(row + i, ((w0 * load8(r0 + i) + w1 * load8(r1 + i)) + w2 * load8(r2 + i)) + w3 * load8(r3 + i));
    for (; i < columns; i++)
        row[i] = ((weights[0] * r0[i] + weights[1] * r1[i]) + weights[2] * r2[i]) + weights[3] * r3[i];
}

/* The gradient of read_along_y: each of the 4 grid rows gets its weight times the row's gradient. */
static void read_along_y_gradient(float *ggrid, int columns, const int32_t *taps, const float *weights, const float *grow) {
    for (int k = 0; k < 4; k++) {
        float *g = ggrid + (size_t)taps[k] * columns;
        v8 w = splat(weights[k]);
        int i = 0;
        for (; i + 8 <= columns; i += 8) store8(g + i, load8(g + i) + w * load8(grow + i));
        for (; i < columns; i++) g[i] += weights[k] * grow[i];
    }
}

/* The sum of squared errors of pixel rows image_rows[0 .. rows) of a width x height frame against
 * `wanted` (a channel per row, rows x width values each), and its gradients added into g_grids and
 * g_weights (shaped as grids and weights). Pixel row image_rows[r] reads row finest_rows[r] of
 * grids[0] (width samples a row: the image row itself, or its place among rows picked); level l > 0 is
 * grid_widths[l] wide, read along y by y_taps and y_weights (levels - 1, height, 4)
 * and along x by factor factors[l - 1] with coefs (levels - 1, 5, 64), or, where the factor is 0,
 * by x_taps and x_weights (levels - 1, width, 4). The layers are weights[k], (dims[k + 1],
 * dims[k] + 1), the bias last. Returns -1 where it could not allocate its buffers. */
double nf_squared_error(int rows, const int64_t *image_rows, const int64_t *finest_rows, int width, int height, int levels,
                        const float *const *grids, const int *grid_widths,
                        const int32_t *y_taps, const float *y_weights, const int *factors, const float *coefs,
                        const int32_t *x_taps, const float *x_weights, int layers, const int *dims,
                        const float *const *weights, const float *wanted, float *const *g_grids, float *const *g_weights) {
    size_t n = (size_t)rows * width;
    int units = 0, widest = 1;
    int *offsets = malloc(sizeof(int) * (layers + 1));
    if (!offsets) return -1.0;
    for (int k = 0; k <= layers; k++) offsets[k] = units, units += dims[k];
    for (int l = 1; l < levels; l++) widest = grid_widths[l] > widest ? grid_widths[l] : widest;
    size_t pitch = (size_t)widest + 2 * PAD + TILE;
    v8 *act = aligned_alloc(32, sizeof(v8) * NV * units), *grad = aligned_alloc(32, sizeof(v8) * NV * units);
    float *padded = calloc((size_t)levels * pitch, sizeof(float)), *gpadded = calloc((size_t)levels * pitch, sizeof(float));
    double total = 0.0;
    if (!act || !grad || !padded || !gpadded) { total = -1.0; rows = 0; }
    for (int r = 0; r < rows; r++) {
        size_t y = (size_t)image_rows[r];
        for (int l = 1; l < levels; l++) {
            int wl = grid_widths[l];
            float *p = padded + l * pitch;
            size_t at = ((size_t)(l - 1) * (size_t)height + y) * 4;
            read_along_y(grids[l], wl, y_taps + at, y_weights + at, p + PAD);
            p[0] = p[1] = p[PAD];
            p[wl + 2] = p[wl + 3] = p[wl + 4] = p[wl + 1];
            memset(gpadded + l * pitch, 0, sizeof(float) * pitch);
        }
        const float *row0 = grids[0] + (size_t)finest_rows[r] * width;
        float *grow0 = g_grids[0] + (size_t)finest_rows[r] * width;
        for (int x0 = 0; x0 < width; x0 += TILE) {
            int nt = width - x0 < TILE ? width - x0 : TILE;
            size_t first = (size_t)r * width + x0;
            float buf[TILE] = {0};
            memcpy(buf, row0 + x0, sizeof(float) * nt);
            for (int v = 0; v < NV; v++) act[v] = load8(buf + 8 * v);
            for (int l = 1; l < levels; l++) {
                int f = factors[l - 1];
                size_t at = ((size_t)(l - 1) * width + x0) * 4;
                if (f) phased_read(padded + l * pitch, x0 / f, f, coefs + (size_t)(l - 1) * TAPS * TILE, act + l * NV);
                else tapped_read(padded + l * pitch + PAD, x_taps + at, x_weights + at, nt, act + l * NV);
            }
            for (int k = 0; k < layers; k++)
                layer_forward(act + offsets[k] * NV, act + offsets[k + 1] * NV, weights[k], dims[k], dims[k + 1], k < layers - 1);
            v8 sums = splat(0.0f);
            for (int c = 0; c < dims[layers]; c++) {
                memset(buf, 0, sizeof buf);
                memcpy(buf, wanted + (size_t)c * n + first, sizeof(float) * nt);
                for (int v = 0; v < NV; v++) {
                    v8 e = act[(offsets[layers] + c) * NV + v] - load8(buf + 8 * v);
                    for (int t = 0; t < 8; t++) if (8 * v + t >= nt) e[t] = 0.0f;
                    sums += e * e;
                    grad[(offsets[layers] + c) * NV + v] = e + e;
                }
            }
            total += hsum(sums);
            for (int k = layers - 1; k >= 0; k--)
                layer_backward(act + offsets[k] * NV, grad + offsets[k + 1] * NV, grad + offsets[k] * NV, weights[k], g_weights[k],
                               dims[k], dims[k + 1], k > 0);
            for (int v = 0; v < NV; v++) store8(buf + 8 * v, grad[v]);
            for (int t = 0; t < nt; t++) grow0[x0 + t] += buf[t];
            for (int l = 1; l < levels; l++) {
                int f = factors[l - 1];
                size_t at = ((size_t)(l - 1) * width + x0) * 4;
                if (f) phased_read_gradient(gpadded + l * pitch, x0 / f, f, coefs + (size_t)(l - 1) * TAPS * TILE, grad + l * NV);
                else tapped_read_gradient(gpadded + l * pitch + PAD, x_taps + at, x_weights + at, nt, grad + l * NV);
            }
        }
        for (int l = 1; l < levels; l++) {
            int wl = grid_widths[l];
            float *p = gpadded + l * pitch;
            p[PAD] += p[0] + p[1];
            p[wl + 1] += (p[wl + 2] + p[wl + 3]) + p[wl + 4];
            size_t at = ((size_t)(l - 1) * (size_t)height + y) * 4;
            read_along_y_gradient(g_grids[l], wl, y_taps + at, y_weights + at, p + PAD);
        }
    }
    free(offsets);
    free(act);
    free(grad);
    free(padded);
    free(gpadded);
    return total;
}
