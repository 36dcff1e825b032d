/* The rate term of a large I-frame's fit, with its gradient, in three passes: see rate.py (_RateOnRows).
 *
 * For one tensor seen as a matrix (or some of its rows): the values the stream codes (a predicted
 * grid's residuals, else the values), their bits in steps under a Laplace prior of their own mean
 * scale (-log2 of the mass of each value's quantisation bin, floored at the coder's 2^-24), and
 * the gradient of factor * (the sum of their natural log-masses) added into the tensor's. Every
 * sum runs in one fixed order. exp and log are Cephes' single-precision polynomials on vectors
 * of 8 (GCC's and Clang's vector extensions).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef float v8 __attribute__((vector_size(32)));
typedef int32_t i8 __attribute__((vector_size(32)));

static inline v8 load8(const float *p) { v8 v; memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }
static inline v8 splat(float x) { return (v8){x, x, x, x, x, x, x, x}; }
static inline v8 select8(i8 mask, v8 yes, v8 no) { return (v8)((mask & (i8)yes) | (~mask & (i8)no)); }
/* The larger and smaller of a and b, NaN where a is NaN (as torch's clamps keep a NaN). */
static inline v8 max8(v8 a, v8 b) { return select8(a < b, b, a); }
static inline v8 min8(v8 a, v8 b) { return select8(a > b, b, a); }
static inline double lanes(v8 v) { return (((double)v[0] + v[1]) + ((double)v[2] + v[3])) + (((double)v[4] + v[5]) + ((double)v[6] + v[7])); }
/* Vectors summed in float lanes before the lanes are added into a double: the value stays within
 * about 3e-7 of a sum in binary64 at 2^20 values, at the speed of float lanes. */
#define FOLD 64

/* e^x for x in [-87, 88]: 2^n times a polynomial on [-ln 2 / 2, ln 2 / 2] (Cephes' expf). */
static inline v8 exp8(v8 x) {
    x = min8(max8(x, splat(-87.0f)), splat(88.0f));
    v8 fx = x * splat(1.44269504088896341f) + splat(0.5f);
    v8 n = __builtin_convertvector(__builtin_convertvector(fx, i8), v8);
    n = select8(n > fx, n - splat(1.0f), n);  /* floor */
    x = x - n * splat(0.693359375f) + n * splat(2.12194440e-4f);
    v8 y = splat(1.9875691500e-4f);
    y = y * x + splat(1.3981999507e-3f);
    y = y * x + splat(8.3334519073e-3f);
    y = y * x + splat(4.1665795894e-2f);
    y = y * x + splat(1.6666665459e-1f);
    y = y * x + splat(5.0000001201e-1f);
    y = y * (x * x) + x + splat(1.0f);
    return y * (v8)((__builtin_convertvector(n, i8) + 127) << 23);
}

/* ln x for normal x > 0 (Cephes' logf). */
static inline v8 log8(v8 x) {
    i8 bits = (i8)x;
    v8 e = __builtin_convertvector((bits >> 23) - 126, v8);
    v8 m = (v8)((bits & 0x007fffff) | 0x3f000000);  /* x = m 2^e, m in [1/2, 1) */
    i8 small = m < splat(0.707106781186547524f);
    e = select8(small, e - splat(1.0f), e);
    m = select8(small, m + m, m) - splat(1.0f);
    v8 z = m * m, y = splat(7.0376836292e-2f);
    y = y * m - splat(1.1514610310e-1f);
    y = y * m + splat(1.1676998740e-1f);
    y = y * m - splat(1.2420140846e-1f);
    y = y * m + splat(1.4249322787e-1f);
    y = y * m - splat(1.6668057665e-1f);
    y = y * m + splat(2.0000714765e-1f);
    y = y * m - splat(2.4999993993e-1f);
    y = y * m + splat(3.3333331174e-1f);
    y = y * m * z + e * splat(-2.12194440e-4f) - splat(0.5f) * z;
    return m + y + e * splat(0.693359375f);
}

/* The guess the stream's prediction makes of value (r, x) of a matrix `columns` wide from its
 * causal neighbours: the left one along row 0 (0 at its start), the upper one at a row's start,
 * (3 left + 2 up - upper-left) / 4 elsewhere. Written with additions only (l + l + l is 3 l
 * rounded once, u + u is 2 u exactly), so that no multiply-add fuses: torch's operators round
 * each step, and a residual that is exactly 0 there is exactly 0 here. */
static inline float guess(const float *m, size_t columns, size_t r, size_t x) {
    const float *row = m + r * columns;
    if (r == 0) return x ? row[x - 1] : 0.0f;
    const float *up = row - columns;
    if (x == 0) return up[0];
    float left = row[x - 1], three_left = (left + left) + left, two_up = up[x] + up[x];
    return ((three_left + two_up) - up[x - 1]) / 4.0f;
}

/* Into *value: factor times the sum over rows `rows` (n_rows of them, each in [0, height), or all
 * `height` where rows is NULL) of the matrix `values` (height x columns) of the natural log-mass
 * of each coded value in steps of `step`, under a Laplace prior whose scale is the mean of those
 * values (at least min_scale); its gradient is added into `gradient` (the matrix's layout).
 * predicted: the coded values are the prediction's residuals. Returns 0, or -1 where it could
 * not allocate. */
int nf_rate(const float *values, int64_t height, int64_t columns, const int64_t *rows, int64_t n_rows,
            int predicted, float step, float min_scale, float floor_, double factor, float *gradient, double *value) {
    if (!rows) n_rows = height;
    size_t n = (size_t)n_rows * columns, padded = (n + 7) / 8 * 8 + 8;
    float *coded = calloc(padded, sizeof(float)), *dv = calloc(padded, sizeof(float));
    if (!coded || !dv) { free(coded); free(dv); return -1; }
    double sum = 0.0;
    for (int64_t i = 0; i < n_rows; i++) {
        size_t r = rows ? (size_t)rows[i] : (size_t)i;
        const float *row = values + r * columns;
        float *out = coded + (size_t)i * columns;
        for (int64_t x = 0; x < columns; x++) {
            out[x] = predicted ? row[x] - guess(values, columns, r, x) : row[x];
            sum += fabsf(out[x] / step);
        }
    }
    float mean = (float)(sum / (double)(n ? n : 1)), scale = mean < min_scale ? min_scale : mean;
    float a_s = 1.0f / scale;
    v8 a = splat(a_s), exp_a = splat(expf(-a_s)), tail = splat(logf(0.5f) + logf(-expm1f(-a_s)));
    v8 inverse = splat(1.0f / expm1f(a_s)), log_sum = splat(0.0f), scale_sum = splat(0.0f);
    double log_total = 0.0, scale_total = 0.0;
    for (size_t i = 0; i < n; i += 8) {
        v8 c = load8(coded + i), x = c / splat(step);
        x = select8(x < splat(0.0f), -x, x);
        i8 real = (i8){0, 1, 2, 3, 4, 5, 6, 7} < (int32_t)(n - i < 8 ? n - i : 8);  /* lanes within the values */
        i8 near = x < splat(0.5f);
        v8 e1 = exp8((min8(x, splat(0.5f)) - splat(0.5f)) * a), e2 = exp_a / e1, both = e1 + e2;
        v8 inner = max8(splat(1.0f) - splat(0.5f) * both, splat(1e-12f));
        v8 beyond = max8(x - splat(0.5f), splat(0.0f));
        v8 raw = select8(near, log8(inner), tail - beyond * a);
        v8 per = select8(raw >= splat(floor_), a, splat(0.0f)), over_inner = per / inner, apart = e2 - e1;
        v8 d_v = select8(near, splat(0.5f) * apart * over_inner, -per);
        v8 d_near = (splat(0.5f) * both + x * apart) * over_inner * (splat(-0.5f) * a);
        v8 d_scale = select8(near, d_near, (beyond - inverse) * a * per);
        log_sum += select8(real, max8(raw, splat(floor_)), splat(0.0f));
        scale_sum += select8(real, d_scale, splat(0.0f));
        v8 sign = select8(c > splat(0.0f), splat(1.0f), select8(c < splat(0.0f), splat(-1.0f), splat(0.0f)));
        store8(dv + i, d_v);
        store8(coded + i, sign / splat(step));
        if ((i / 8) % FOLD == FOLD - 1 || i + 8 >= n) {
            log_total += lanes(log_sum);
            scale_total += lanes(scale_sum);
            log_sum = scale_sum = splat(0.0f);
        }
    }
    float through = mean >= min_scale ? (float)(scale_total / (double)(n ? n : 1)) : 0.0f;
    for (int64_t i = 0; i < n_rows; i++) {
        size_t r = rows ? (size_t)rows[i] : (size_t)i;
        float *g = gradient + r * columns, *up = r ? g - columns : g;  /* the row above, where there is one */
        const float *d = dv + (size_t)i * columns, *s = coded + (size_t)i * columns;
        for (int64_t x = 0; x < columns; x++) {
            float d_coded = (float)factor * (d[x] + through) * s[x];
            g[x] += d_coded;
            if (!predicted) continue;
            if (r == 0) { if (x) g[x - 1] -= d_coded; }
            else if (x == 0) up[0] -= d_coded;
            else { g[x - 1] -= 0.75f * d_coded; up[x] -= 0.5f * d_coded; up[x - 1] += 0.25f * d_coded; }
        }
    }
    free(coded);
    free(dv);
    *value = factor * log_total;
    return 0;
}
