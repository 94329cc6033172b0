/* The re-check's arithmetic after the inverse dynamics (speedopt/timing/check.py): the peaks
 * between samples of interval_peaks and the sampled peaks of check_samples.
 *
 * The numpy code in check.py is the reference: every value here comes from the same
 * floating-point operations in the same order (compiled without fast-math or fused multiply-adds),
 * and numpy's rules for NaN and comparisons are kept (np.maximum / np.minimum / max-reduce
 * propagate NaN, np.clip is max-then-min, np.sign, np.searchsorted's order with NaN last), so
 * the results are bit-identical to it (tests/timing/test_check_kernel.py holds them to it).
 * Arrays are C-contiguous float64 (N, 4) per drive unless said otherwise; indices are int64.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define D 4 /* drives */

static inline double np_maximum(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_minimum(double a, double b) { return (a <= b || a != a) ? a : b; }
/* numpy's clip for floats: the larger of x and lo (x if NaN), then the smaller of that and hi */
static inline double np_clip(double x, double lo, double hi) {
    double y = (x != x) ? x : (x > lo ? x : lo);
    return (y != y) ? y : (y < hi ? y : hi);
}
static inline double np_sign(double x) { return x > 0.0 ? 1.0 : (x < 0.0 ? -1.0 : (x == 0.0 ? 0.0 : x)); }
/* numpy's sort order for floats: NaN after everything */
static inline int np_less(double a, double b) { return a < b || (b != b && a == a); }
/* a running max-reduce as numpy's (NaN once seen stays) */
static inline double reduce_max(double acc, double x) { return (acc != acc) ? acc : ((x != x || x > acc) ? x : acc); }

/* np.searchsorted(b, v, "left") and "right" on a sorted b of n values, walking from a guess pos
 * (a few steps where successive values are close): exact for a sorted b, whatever the guess */
static inline int64_t walk_left(const double *b, int64_t n, double v, int64_t pos) {
    while (pos < n && np_less(b[pos], v)) pos++;
    while (pos > 0 && !np_less(b[pos - 1], v)) pos--;
    return pos;
}
static inline int64_t walk_right(const double *b, int64_t n, double v, int64_t pos) {
    while (pos < n && !np_less(v, b[pos])) pos++;
    while (pos > 0 && np_less(v, b[pos - 1])) pos--;
    return pos;
}
/* b sorted in numpy's order (np.searchsorted's results are only defined then) */
static int sorted(const double *b, int64_t n) {
    for (int64_t i = 1; i < n; i++)
        if (np_less(b[i], b[i - 1])) return 0;
    return 1;
}

typedef struct { double y0, d01, c2; } Quadratic;

/* check.py's _newton: through (0, y0), (x1, y1), (x2, y2) */
static inline Quadratic newton(double y0, double y1, double y2, double x1, double x2, double x21) {
    Quadratic q;
    q.y0 = y0;
    q.d01 = (y1 - y0) / x1;
    q.c2 = ((y2 - y1) / x21 - q.d01) / x2;
    return q;
}
static inline double at(Quadratic q, double x1, double u) { return q.y0 + (q.d01 + q.c2 * (u - x1)) * u; }
static inline double vertex(Quadratic q, double x1) {
    double u = (q.c2 != 0.0) ? 0.5 * x1 - q.d01 / (2.0 * q.c2) : 1.0;
    return np_clip(u, 0.0, 1.0);
}

/* interval_peaks on m intervals of `per` samples each.
 * regular (m * per + 1): the sample indices of the law's check times, then the end;
 * f, qd, qdd: the samples; sd (N,): their path speeds; law_s, law_sd (m + 1): the grid;
 * b (nb,): the path's breakpoints (sorted); x (3,): the fractions of the three modelled samples;
 * rest: the speed below which a drive is near rest; visc: the viscous coefficient.
 * Out: peak and frac (m, 4 limits, 4 drives) as check.py's, and model_max (4 limits, 4 drives):
 * each limit's largest peak over the intervals per drive (NaN-propagating, as column_max).
 * Returns 0, or -1 (nothing done) if b is not sorted. */
static inline __attribute__((always_inline)) int64_t
peaks_between(int64_t m, int64_t per, const int64_t *regular, const double *f, const double *qd, const double *qdd,
              const double *sd, const double *law_s, const double *law_sd, const double *b, int64_t nb,
              const double *x, double rest, double visc, double *peak, double *frac, double *model_max, int write) {
    if (!sorted(b, nb)) return -1;
    int64_t lo = 0, hi = 0;
    const int64_t pick1 = per / 2, pick2 = per - 1;
    const double x1 = x[1], x2 = x[2], x21 = x[2] - x[1];
    const double s_first = law_s[0];
    for (int i = 0; i < 4 * D; i++) model_max[i] = -INFINITY;
    for (int64_t k = 0; k < m; k++) {
        const int64_t *row = regular + k * per;
        const int64_t end = row[per];  /* the next interval's first sample, or the end */
        const int64_t c0 = row[0], c1 = row[pick1], c2 = row[pick2];
        /* no breakpoint strictly inside the interval */
        double s0 = law_s[k] - s_first, s1 = law_s[k + 1] - s_first;
        double eps = 1e-12 + 1e-9 * (s1 - s0);
        hi = walk_left(b, nb, s1 - eps, hi);
        lo = walk_right(b, nb, s0 + eps, lo);
        int no_break = hi <= lo;
        double v2a = law_sd[k] * law_sd[k], v2b = law_sd[k + 1] * law_sd[k + 1];
        double dv2 = v2b - v2a;
        double sd0 = sd[c0], sd1 = sd[c1], sd2 = sd[c2];
        for (int d = 0; d < D; d++) {
            double way = np_sign(qd[c0 * D + d]);
            double slowest = way * qd[end * D + d];
            for (int64_t j = 0; j < per; j++) slowest = np_minimum(slowest, way * qd[row[j] * D + d]);
            int smooth = (slowest > rest) && no_break;
            if (!write && !smooth) {  /* (its peak is 0: only the maxima are wanted) */
                for (int l = 0; l < 4; l++) model_max[l * D + d] = reduce_max(model_max[l * D + d], 0.0);
                continue;
            }
            double fa = f[c0 * D + d], fb = f[c1 * D + d], fc = f[c2 * D + d];
            double qa = qd[c0 * D + d], qb = qd[c1 * D + d], qc = qd[c2 * D + d];
            Quadratic rate = newton(sd0 > 0 ? qa / sd0 : 0.0, sd1 > 0 ? qb / sd1 : 0.0, sd2 > 0 ? qc / sd2 : 0.0,
                                    x1, x2, x21);
            Quadratic less = newton(fa - visc * qa, fb - visc * qb, fc - visc * qc, x1, x2, x21);
            Quadratic acc = newton(qdd[c0 * D + d], qdd[c1 * D + d], qdd[c2 * D + d], x1, x2, x21);
            double u[4];
            u[0] = vertex(newton(fa, fb, fc, x1, x2, x21), x1);
            u[1] = vertex(newton(fa * qa, fb * qb, fc * qc, x1, x2, x21), x1);
            u[2] = vertex(newton(qa, qb, qc, x1, x2, x21), x1);
            u[3] = 1.0;
            double speed[4], force[4];
            for (int p = 0; p < 4; p++) {
                double v2 = v2a + dv2 * u[p];
                speed[p] = at(rate, x1, u[p]) * sqrt(np_maximum(v2, 0.0));
                force[p] = at(less, x1, u[p]) + visc * speed[p];
            }
            double u_acc = vertex(acc, x1);
            double inside[4] = {fabs(force[0]), fabs(force[1] * speed[1]), fabs(speed[2]), fabs(at(acc, x1, u_acc))};
            double at_end[4] = {fabs(force[3]), fabs(force[3] * speed[3]), fabs(speed[3]), fabs(at(acc, x1, 1.0))};
            double where[4] = {u[0], u[1], u[2], u_acc};
            for (int l = 0; l < 4; l++) {
                double v = smooth ? np_maximum(inside[l], at_end[l]) : 0.0;
                if (write) {
                    int64_t o = (k * 4 + l) * D + d;
                    peak[o] = v;
                    frac[o] = inside[l] > at_end[l] ? where[l] : 1.0;
                }
                model_max[l * D + d] = reduce_max(model_max[l * D + d], v);
            }
        }
    }
    return 0;
}

int64_t interval_peaks(int64_t m, int64_t per, const int64_t *regular, const double *f, const double *qd,
                       const double *qdd, const double *sd, const double *law_s, const double *law_sd,
                       const double *b, int64_t nb, const double *x, double rest, double visc,
                       double *peak, double *frac, double *model_max) {
    return peaks_between(m, per, regular, f, qd, qdd, sd, law_s, law_sd, b, nb, x, rest, visc, peak, frac,
                         model_max, 1);
}

/* ---- interval_peaks' maxima four drives at a time ----
 * The drives' lanes in GCC/Clang vector types: + - * / and the comparisons act lane by lane with
 * IEEE arithmetic, so every lane is the scalar code's value to the bit (sqrt and the selections
 * lane by lane too).  It is compiled for AVX2 (four lanes per instruction, no FMA: the flags'
 * -ffp-contract=off holds) and runs where the processor has it (else the scalar code above: GCC
 * lowers four-lane vectors to slower code without AVX); elsewhere than x86 the scalar code. */
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define VECTOR_TARGET __attribute__((target("avx2")))
#define VECTOR_SUPPORTED() __builtin_cpu_supports("avx2")
#else
#define VECTOR_TARGET
#define VECTOR_SUPPORTED() 0
#endif
/* whether the lanes' code runs: -1 not yet decided (then: where the processor has AVX2) */
static int lanes_state = -1;
static int use_lanes(void) {
    if (lanes_state < 0) lanes_state = VECTOR_SUPPORTED() ? 1 : 0;
    return lanes_state;
}
/* the tests' switch: 0 the scalar code, 1 the lanes' where supported, -1 decide again; returns
 * whether the lanes' code runs now */
int64_t check_lanes(int64_t mode) {
    lanes_state = mode == 0 ? 0 : (mode > 0 && VECTOR_SUPPORTED() ? 1 : -1);
    return use_lanes();
}

typedef double v4d __attribute__((vector_size(4 * sizeof(double))));
typedef int64_t v4l __attribute__((vector_size(4 * sizeof(int64_t))));

VECTOR_TARGET static inline v4d v_load(const double *p) { v4d v; __builtin_memcpy(&v, p, sizeof v); return v; }
VECTOR_TARGET static inline v4d v_all(double x) { v4d v = {x, x, x, x}; return v; }
/* m ? a : b lane by lane (m lanes all ones or all zeros, as comparisons give) */
VECTOR_TARGET static inline v4d v_sel(v4l m, v4d a, v4d b) { return (v4d)((m & (v4l)a) | (~m & (v4l)b)); }
VECTOR_TARGET static inline v4d v_maximum(v4d a, v4d b) { return v_sel((a >= b) | (a != a), a, b); }
VECTOR_TARGET static inline v4d v_minimum(v4d a, v4d b) { return v_sel((a <= b) | (a != a), a, b); }
VECTOR_TARGET static inline v4d v_clip01(v4d x) {
    v4d y = v_sel(x != x, x, v_sel(x > 0.0, x, v_all(0.0)));
    return v_sel(y != y, y, v_sel(y < 1.0, y, v_all(1.0)));
}
VECTOR_TARGET static inline v4d v_sign(v4d x) {
    return v_sel(x > 0.0, v_all(1.0), v_sel(x < 0.0, v_all(-1.0), v_sel(x == 0.0, v_all(0.0), x)));
}
VECTOR_TARGET static inline v4d v_abs(v4d x) {
    return (v4d)((v4l)x & (v4l){INT64_MAX, INT64_MAX, INT64_MAX, INT64_MAX});
}
VECTOR_TARGET static inline v4d v_sqrt(v4d x) { v4d r; for (int d = 0; d < D; d++) r[d] = sqrt(x[d]); return r; }
VECTOR_TARGET static inline v4d v_reduce_max(v4d acc, v4d x) {
    return v_sel(acc != acc, acc, v_sel((x != x) | (x > acc), x, acc));
}

typedef struct { v4d y0, d01, c2; } Quadratics;

VECTOR_TARGET static inline Quadratics v_newton(v4d y0, v4d y1, v4d y2, double x1, double x2, double x21) {
    Quadratics q;
    q.y0 = y0;
    q.d01 = (y1 - y0) / x1;
    q.c2 = ((y2 - y1) / x21 - q.d01) / x2;
    return q;
}
VECTOR_TARGET static inline v4d v_at(Quadratics q, double x1, v4d u) { return q.y0 + (q.d01 + q.c2 * (u - x1)) * u; }
VECTOR_TARGET static inline v4d v_vertex(Quadratics q, double x1) {
    v4d u = v_sel(q.c2 != 0.0, 0.5 * x1 - q.d01 / (2.0 * q.c2), v_all(1.0));
    return v_clip01(u);
}

/* interval_peaks' model_max alone (peak and frac not written): peaks_between's values, the four
 * drives as lanes */
VECTOR_TARGET static int64_t
interval_maxima_lanes(int64_t m, int64_t per, const int64_t *regular, const double *f, const double *qd,
                      const double *qdd, const double *sd, const double *law_s, const double *law_sd,
                      const double *b, int64_t nb, const double *x, double rest, double visc, double *model_max) {
    if (!sorted(b, nb)) return -1;
    int64_t lo = 0, hi = 0;
    const int64_t pick1 = per / 2, pick2 = per - 1;
    const double x1 = x[1], x2 = x[2], x21 = x[2] - x[1];
    const double s_first = law_s[0];
    v4d top[4];
    for (int l = 0; l < 4; l++) top[l] = v_all(-INFINITY);
    const v4d zero = v_all(0.0), one = v_all(1.0);
    for (int64_t k = 0; k < m; k++) {
        const int64_t *row = regular + k * per;
        const int64_t end = row[per];
        const int64_t c0 = row[0], c1 = row[pick1], c2 = row[pick2];
        double s0 = law_s[k] - s_first, s1 = law_s[k + 1] - s_first;
        double eps = 1e-12 + 1e-9 * (s1 - s0);
        hi = walk_left(b, nb, s1 - eps, hi);
        lo = walk_right(b, nb, s0 + eps, lo);
        v4d qa = v_load(qd + c0 * D);
        v4d way = v_sign(qa);
        v4d slowest = way * v_load(qd + end * D);
        for (int64_t j = 0; j < per; j++) slowest = v_minimum(slowest, way * v_load(qd + row[j] * D));
        v4l smooth = (slowest > rest);
        if (!(hi <= lo)) smooth = (v4l){0, 0, 0, 0};
        if (!(smooth[0] | smooth[1] | smooth[2] | smooth[3])) {  /* (every peak 0) */
            for (int l = 0; l < 4; l++) top[l] = v_reduce_max(top[l], zero);
            continue;
        }
        double v2a = law_sd[k] * law_sd[k], v2b = law_sd[k + 1] * law_sd[k + 1];
        double dv2 = v2b - v2a;
        double sd0 = sd[c0], sd1 = sd[c1], sd2 = sd[c2];
        v4d fa = v_load(f + c0 * D), fb = v_load(f + c1 * D), fc = v_load(f + c2 * D);
        v4d qb = v_load(qd + c1 * D), qc = v_load(qd + c2 * D);
        Quadratics rate = v_newton(sd0 > 0 ? qa / sd0 : zero, sd1 > 0 ? qb / sd1 : zero, sd2 > 0 ? qc / sd2 : zero,
                                   x1, x2, x21);
        Quadratics less = v_newton(fa - visc * qa, fb - visc * qb, fc - visc * qc, x1, x2, x21);
        Quadratics acc = v_newton(v_load(qdd + c0 * D), v_load(qdd + c1 * D), v_load(qdd + c2 * D), x1, x2, x21);
        v4d u[4];
        u[0] = v_vertex(v_newton(fa, fb, fc, x1, x2, x21), x1);
        u[1] = v_vertex(v_newton(fa * qa, fb * qb, fc * qc, x1, x2, x21), x1);
        u[2] = v_vertex(v_newton(qa, qb, qc, x1, x2, x21), x1);
        u[3] = one;
        v4d speed[4], force[4];
        for (int p = 0; p < 4; p++) {
            v4d v2 = v2a + dv2 * u[p];
            speed[p] = v_at(rate, x1, u[p]) * v_sqrt(v_maximum(v2, zero));
            force[p] = v_at(less, x1, u[p]) + visc * speed[p];
        }
        v4d u_acc = v_vertex(acc, x1);
        v4d inside[4] = {v_abs(force[0]), v_abs(force[1] * speed[1]), v_abs(speed[2]), v_abs(v_at(acc, x1, u_acc))};
        v4d at_end[4] = {v_abs(force[3]), v_abs(force[3] * speed[3]), v_abs(speed[3]), v_abs(v_at(acc, x1, one))};
        for (int l = 0; l < 4; l++)
            top[l] = v_reduce_max(top[l], v_sel(smooth, v_maximum(inside[l], at_end[l]), zero));
    }
    for (int l = 0; l < 4; l++)
        for (int d = 0; d < D; d++) model_max[l * D + d] = top[l][d];
    return 0;
}

/* interval_peaks' model_max alone (peak and frac not written) */
static int64_t interval_maxima_scalar(int64_t m, int64_t per, const int64_t *regular, const double *f, const double *qd,
                               const double *qdd, const double *sd, const double *law_s, const double *law_sd,
                               const double *b, int64_t nb, const double *x, double rest, double visc,
                               double *model_max) {
    return peaks_between(m, per, regular, f, qd, qdd, sd, law_s, law_sd, b, nb, x, rest, visc, 0, 0, model_max, 0);
}

static int64_t interval_maxima(int64_t m, int64_t per, const int64_t *regular, const double *f, const double *qd,
                               const double *qdd, const double *sd, const double *law_s, const double *law_sd,
                               const double *b, int64_t nb, const double *x, double rest, double visc,
                               double *model_max) {
    return (use_lanes() ? interval_maxima_lanes : interval_maxima_scalar)(m, per, regular, f, qd, qdd, sd, law_s,
                                                                          law_sd, b, nb, x, rest, visc, model_max);
}

/* check_peaks' pass over the samples with their own jerk, the four drives as lanes: top (5
 * limits x 4 drives) and the trapezoids' terms w_pos, w_net (n - 1 each), the scalar loop's values */
VECTOR_TARGET static void sample_tops_lanes(int64_t n, const double *t, const double *f, const double *qd,
                                            const double *qdd, double top_out[5][D], double *w_pos, double *w_net) {
    v4d top[5];
    for (int l = 0; l < 5; l++) top[l] = v_all(-INFINITY);
    const v4d zero = v_all(0.0);
    double prev_pos = 0.0, prev_net = 0.0;
    v4d prev_qdd = zero;
    for (int64_t i = 0; i < n; i++) {
        v4d fi = v_load(f + i * D), qi = v_load(qd + i * D), ai = v_load(qdd + i * D);
        v4d p = fi * qi;
        top[0] = v_reduce_max(top[0], v_abs(fi));
        top[1] = v_reduce_max(top[1], v_abs(p));
        top[2] = v_reduce_max(top[2], v_abs(qi));
        top[3] = v_reduce_max(top[3], v_abs(ai));
        v4d pos = v_maximum(p, zero);
        double row_pos = (((0.0 + pos[0]) + pos[1]) + pos[2]) + pos[3];
        double row_net = (((0.0 + p[0]) + p[1]) + p[2]) + p[3];
        if (i) {
            double dt = t[i] - t[i - 1];
            v4d j = (ai - prev_qdd) / dt;
            top[4] = v_reduce_max(top[4], v_abs(dt > 0 ? j : zero));
            w_pos[i - 1] = dt * (row_pos + prev_pos) / 2.0;
            w_net[i - 1] = dt * (row_net + prev_net) / 2.0;
        }
        prev_qdd = ai;
        prev_pos = row_pos;
        prev_net = row_net;
    }
    for (int l = 0; l < 5; l++)
        for (int d = 0; d < D; d++) top_out[l][d] = top[l][d];
}

/* numpy's pairwise summation of n doubles (add.reduce on a contiguous array: blocks of 8
 * partial sums up to 128 values, halves beyond) */
static double pairwise_sum(const double *a, int64_t n) {
    if (n < 8) {
        double res = -0.0;
        for (int64_t i = 0; i < n; i++) res += a[i];
        return res;
    }
    if (n <= 128) {
        double r[8], res;
        int64_t i;
        for (int j = 0; j < 8; j++) r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[i + j];
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_sum(a, n2) + pairwise_sum(a + n2, n - n2);
}

/* check_samples after the samples, in one pass over the n samples: the largest |f|, |f qd|, |qd|,
 * |qdd| and (n > 1) |jerk| per drive (peaks, 5 limits x 4 drives; jerk as check.py's
 * jerk_by_differences, 0 where two samples share a time; with own_jerk 0, from the nj samples tj,
 * qddj instead), raised to the peaks between samples model_max (4 limits, 4 drives) if
 * has_model, and per limit l with a bound (bounds[l] not NaN): util[l] = the largest peak /
 * bound, added[l] = the largest rise by the model / bound, over[l * 4 + d] = 1 where the peak is
 * beyond bound * scale.  energy[0]: the trapezoid integral of the positive power summed over the
 * drives, energy[1]: of the power (np.trapezoid's arithmetic, numpy's summation order; the sums
 * over drives as row_sums').  work: 2 (n - 1) doubles of scratch. */
void check_peaks(int64_t n, const double *t, const double *f, const double *qd, const double *qdd,
                 int64_t own_jerk, int64_t nj, const double *tj, const double *qddj, int64_t has_model,
                 const double *model_max, const double *bounds, double scale, double *peaks, double *added,
                 double *util, double *over, double *energy, double *work) {
    double top[5][D];
    for (int l = 0; l < 5; l++)
        for (int d = 0; d < D; d++) top[l][d] = -INFINITY;
    double *w_pos = work, *w_net = work + (n > 1 ? n - 1 : 0);
    double prev_pos = 0.0, prev_net = 0.0;
    if (own_jerk && use_lanes()) sample_tops_lanes(n, t, f, qd, qdd, top, w_pos, w_net);
    else for (int64_t i = 0; i < n; i++) {
        double row_pos = 0.0, row_net = 0.0;
        double dt = i ? t[i] - t[i - 1] : 0.0;
        for (int d = 0; d < D; d++) {
            int64_t o = i * D + d;
            double p = f[o] * qd[o];
            top[0][d] = reduce_max(top[0][d], fabs(f[o]));
            top[1][d] = reduce_max(top[1][d], fabs(p));
            top[2][d] = reduce_max(top[2][d], fabs(qd[o]));
            top[3][d] = reduce_max(top[3][d], fabs(qdd[o]));
            if (i && own_jerk) {
                double j = (qdd[o] - qdd[o - D]) / dt;
                top[4][d] = reduce_max(top[4][d], fabs(dt > 0 ? j : 0.0));
            }
            row_pos += np_maximum(p, 0.0);
            row_net += p;
        }
        if (i) {
            w_pos[i - 1] = dt * (row_pos + prev_pos) / 2.0;
            w_net[i - 1] = dt * (row_net + prev_net) / 2.0;
        }
        prev_pos = row_pos;
        prev_net = row_net;
    }
    if (!own_jerk)
        for (int64_t i = 1; i < nj; i++) {
            double dt = tj[i] - tj[i - 1];
            for (int d = 0; d < D; d++) {
                double j = (qddj[i * D + d] - qddj[(i - 1) * D + d]) / dt;
                top[4][d] = reduce_max(top[4][d], fabs(dt > 0 ? j : 0.0));
            }
        }
    for (int l = 0; l < 5; l++) {
        double rise = -INFINITY, largest = -INFINITY;
        for (int d = 0; d < D; d++) {
            double p = top[l][d];
            if (has_model && l < 4) {
                double raised = np_maximum(p, model_max[l * D + d]);
                rise = reduce_max(rise, raised - p);
                p = raised;
            }
            peaks[l * D + d] = p;
            largest = reduce_max(largest, p);
        }
        double bound = bounds[l];
        added[l] = rise / bound;
        util[l] = largest / bound;
        for (int d = 0; d < D; d++)
            over[l * D + d] = (bound == bound && peaks[l * D + d] > bound * scale) ? 1.0 : 0.0;
    }
    energy[0] = 0.0 + pairwise_sum(w_pos, n - 1);
    energy[1] = 0.0 + pairwise_sum(w_net, n - 1);
}

/* ---- the sample times of a grid law (laws.py: GridLaw.check_times, times_at, state) ---- */

static inline int64_t clip_index(int64_t i, int64_t lo, int64_t hi) { return i < lo ? lo : (i > hi ? hi : i); }

/* laws.py's _time_to_reach: time to cover d from speed v0 at constant acceleration a */
static inline double time_to_reach(double v0, double a, double d) {
    double disc = sqrt(np_maximum(v0 * v0 + 2 * a * d, 0.0));
    return (v0 + disc > 0) ? 2 * d / (v0 + disc) : 0.0;
}

/* A grid law's check times (m * per + 1: GridLaw.check_times with `per` fractions j / per), the
 * times at the path positions at_s (na, sorted: GridLaw.times_at), their union (np.union1d) in
 * times, the index in times of each check time (np.searchsorted) in regular, and the law's
 * state (s, sd, sdd: GridLaw.state) at every time.  law_s, law_sd, law_t: m + 1 grid values;
 * law_sdd: m.  Scratch: check (m * per + 1), at_t (na).  Returns the number of times, or -1
 * where the union is not a plain merge (a time list out of order, a NaN or a negative zero) or
 * the grid is not sorted: the caller takes numpy's way then. */
int64_t grid_sample_times(int64_t m, int64_t per, const double *law_s, const double *law_sd, const double *law_t,
                          const double *law_sdd, double duration, int64_t na, const double *at_s, double *check,
                          double *at_t, double *times, int64_t *regular, double *s, double *sd, double *sdd) {
    const int64_t nc = m * per + 1;
    for (int64_t k = 0; k < m; k++) {
        double ds = law_s[k + 1] - law_s[k];
        for (int64_t j = 0; j < per; j++) {
            double s_in = law_s[k] + ds * ((double)j / (double)per);
            check[k * per + j] = law_t[k] + time_to_reach(law_sd[k], law_sdd[k], s_in - law_s[k]);
        }
    }
    check[nc - 1] = duration;
    if (!sorted(law_s, m + 1) || !sorted(law_t, m + 1)) return -1;
    const double s_lo = law_s[0], s_hi = law_s[m];
    int64_t pos = 0;
    for (int64_t i = 0; i < na; i++) {
        double x = np_clip(at_s[i], s_lo, s_hi);
        pos = walk_right(law_s, m + 1, x, pos);
        int64_t k = clip_index(pos - 1, 0, m - 1);
        double ds = law_s[k + 1] - law_s[k];
        double d = np_clip(x - law_s[k], 0.0, ds);
        at_t[i] = law_t[k] + time_to_reach(law_sd[k], law_sdd[k], d);
    }
    for (int64_t i = 0; i < nc; i++)
        if (check[i] != check[i] || (check[i] == 0.0 && signbit(check[i])) || (i && check[i] < check[i - 1])) return -1;
    for (int64_t i = 0; i < na; i++)
        if (at_t[i] != at_t[i] || (at_t[i] == 0.0 && signbit(at_t[i])) || (i && at_t[i] < at_t[i - 1])) return -1;
    int64_t a = 0, b = 0, n = 0;
    while (a < nc || b < na) {
        int from_check = b >= na || (a < nc && check[a] <= at_t[b]);
        double v = from_check ? check[a] : at_t[b];
        if (n == 0 || v != times[n - 1]) times[n++] = v;
        if (from_check) regular[a++] = n - 1; else b++;
    }
    pos = 0;
    for (int64_t i = 0; i < n; i++) {
        double tc = np_clip(times[i], 0.0, duration);
        pos = walk_right(law_t, m + 1, tc, pos);
        int64_t k = clip_index(pos - 1, 0, m - 1);
        double tau = tc - law_t[k], u = law_sdd[k];
        s[i] = law_s[k] + law_sd[k] * tau + 0.5 * u * (tau * tau);
        sd[i] = law_sd[k] + u * tau;
        sdd[i] = u;
    }
    return n;
}

/* ---- a window re-check in few calls (check.py: _check_grid_window) ---- */

/* grid.py's refine_by_turning before its arccos: the tip directions d (n, 4; x, y, z used) made
 * unit (0 where the length is 0), the clipped dot products of neighbours in dots (n - 1), and
 * flat[k] = 1 where either neighbour has no direction (the tip does not turn there): row_sums'
 * order (0.0, then x, y, z), np.divide's, np.clip's. */
void turn_dots(int64_t n, const double *d, double *unit, double *dots, double *flat) {
    for (int64_t i = 0; i < n; i++) {
        const double *r = d + i * 4;
        double norm = sqrt(((0.0 + r[0] * r[0]) + r[1] * r[1]) + r[2] * r[2]);
        for (int c = 0; c < 3; c++) unit[i * 4 + c] = norm > 0 ? r[c] / norm : 0.0;
        unit[i * 4 + 3] = norm;
    }
    for (int64_t k = 0; k + 1 < n; k++) {
        const double *a = unit + (k + 1) * 4, *b = unit + k * 4;
        dots[k] = np_clip(((0.0 + a[0] * b[0]) + a[1] * b[1]) + a[2] * b[2], -1.0, 1.0);
        flat[k] = (a[3] == 0 || b[3] == 0) ? 1.0 : 0.0;
    }
}

/* values v in numpy's union1d terms: finite or infinite, no NaN, no negative zero */
static inline int plain(double v) { return v == v && !(v == 0.0 && signbit(v)); }

/* np.union1d of two sorted (non-decreasing) lists of plain values: their merge, equal values once.
 * Returns the length, or -1 if a list is out of order or holds a value that is not plain. */
static int64_t merge_unique(const double *a, int64_t na, const double *b, int64_t nb, double *out) {
    for (int64_t i = 0; i < na; i++) if (!plain(a[i]) || (i && a[i] < a[i - 1])) return -1;
    for (int64_t i = 0; i < nb; i++) if (!plain(b[i]) || (i && b[i] < b[i - 1])) return -1;
    int64_t i = 0, j = 0, n = 0;
    while (i < na || j < nb) {
        double v = (j >= nb || (i < na && a[i] <= b[j])) ? a[i++] : b[j++];
        if (n == 0 || v != out[n - 1]) out[n++] = v;
    }
    return n;
}

/* The rest of refine_by_turning (from turn = arccos(dots), flat as turn_dots gives) on the na
 * sorted unique positions at_s, then grid_sample_times on the refined positions, then the
 * samples a solve's grid has evaluated: check.py's _grid_states and Trajectory._states' split.
 * refined: scratch of na + cap values, cap the most extra points the caller has room for (more:
 * -2 is returned with their number in counts[0]); check, at_t: grid_sample_times' scratch
 * (m * per + 1, and na + cap).  grid_s (gn values, or gn = -1 for no grid): the grid's
 * points, known where its first m equal the law's (then rows (m) are the indices of the
 * samples at the law's grid points and known[0] = 1).  others (n): the indices of the other
 * samples, s_others their positions; counts[0] = the number of samples, counts[1] = of
 * others.  times, s, sd, sdd, others, s_others: room for m * per + 1 + na + cap.  Returns the
 * number of samples, -2 (see refined), or -1 where numpy's way must be taken (see
 * grid_sample_times, merge_unique; a turn NaN or huge; the rows not increasing). */
int64_t window_samples(int64_t na, const double *at_s, const double *turn, const double *flat, double max_turn,
                       int64_t cap, double *refined, int64_t m, int64_t per, const double *law_s,
                       const double *law_sd, const double *law_t, const double *law_sdd, double duration,
                       double *check, double *at_t, double *times, int64_t *regular, double *s, double *sd,
                       double *sdd, int64_t gn, const double *grid_s, int64_t *rows, int64_t *known,
                       int64_t *others, double *s_others, int64_t *counts) {
    /* the extra points, in order, after at_s in refined */
    double *extra = refined + na;
    int64_t ne = 0;
    for (int64_t k = 0; k + 1 < na; k++) {
        if (flat[k] != 0.0) continue;
        double q = ceil(turn[k] / max_turn);
        if (!(q == q) || q > 1e9) return -1;
        int64_t e = (int64_t)q - 1;
        if (e <= 0) continue;
        if (ne + e > cap) { ne += e; continue; }  /* (counted only: -2 below) */
        double lo = at_s[k], span = at_s[k + 1] - at_s[k];
        for (int64_t step = 1; step <= e; step++) extra[ne++] = lo + ((double)step / (double)(e + 1)) * span;
    }
    if (ne > cap) { counts[0] = ne; return -2; }
    const double *pos = at_s;
    int64_t np_ = na;
    if (ne) {  /* (refine_by_turning gives its input itself where nothing is added) */
        int64_t nm = merge_unique(at_s, na, extra, ne, at_t);
        if (nm < 0) return -1;
        for (int64_t i = 0; i < nm; i++) refined[i] = at_t[i];
        pos = refined;
        np_ = nm;
    }
    int64_t n = grid_sample_times(m, per, law_s, law_sd, law_t, law_sdd, duration, np_, pos, check, at_t, times,
                                  regular, s, sd, sdd);
    if (n < 0) return -1;
    known[0] = 0;
    int64_t nr = 0;
    if (gn >= m) {
        int same = 1;
        for (int64_t k = 0; k < m; k++)
            if (!(grid_s[k] == law_s[k])) { same = 0; break; }
        if (same) {
            for (int64_t k = 0; k < m; k++) {
                rows[k] = regular[k * per];
                if (k && rows[k] <= rows[k - 1]) return -1;
            }
            known[0] = 1;
            nr = m;
        }
    }
    int64_t r = 0, no = 0;
    for (int64_t i = 0; i < n; i++) {
        if (r < nr && rows[r] == i) { r++; continue; }
        others[no] = i;
        s_others[no++] = s[i];
    }
    counts[0] = n;
    counts[1] = no;
    return n;
}

/* Trajectory._states' tables from the evaluated samples (the others, in order) and the grid's
 * (at rows, nr of them, increasing): tip and pose gathered, pose rate dp sd and acceleration
 * dp sdd + ddp sd^2 (states_from_tip's order). */
void window_states(int64_t n, int64_t nr, const int64_t *rows, const double *e_tip, const double *e_p,
                   const double *e_dp, const double *e_ddp, const double *g_tip, const double *g_p,
                   const double *g_dp, const double *g_ddp, const double *sd, const double *sdd, double *tip,
                   double *p, double *pd, double *pdd) {
    int64_t r = 0, e = 0;
    for (int64_t i = 0; i < n; i++) {
        const double *t_, *p_, *dp, *ddp;
        if (r < nr && rows[r] == i) {
            t_ = g_tip + r * D; p_ = g_p + r * D; dp = g_dp + r * D; ddp = g_ddp + r * D;
            r++;
        } else {
            t_ = e_tip + e * D; p_ = e_p + e * D; dp = e_dp + e * D; ddp = e_ddp + e * D;
            e++;
        }
        double v = sd[i], a = sdd[i], v2 = v * v;
        for (int d = 0; d < D; d++) {
            tip[i * D + d] = t_[d];
            p[i * D + d] = p_[d];
            pd[i * D + d] = dp[d] * v;
            pdd[i * D + d] = dp[d] * a + ddp[d] * v2;
        }
    }
}

/* interval_peaks (when per >= 3) and check_peaks of a grid law's window in one call, the
 * samples' own jerk (check_trajectory without check_jerk): params = the three fractions x, rest,
 * visc, the five bounds (NaN: none), scale; out (52) = peaks (5 x 4), added (5), util (5), over
 * (5 x 4), energy (2) as check_peaks gives them.  Returns 0, or -1 where interval_peaks did
 * nothing (breakpoints out of order) or memory ran out: the caller takes the separate calls. */
int64_t window_verdicts(int64_t n, int64_t m, int64_t per, const int64_t *regular, const double *t, const double *f,
                        const double *qd, const double *qdd, const double *sd, const double *law_s,
                        const double *law_sd, const double *b, int64_t nb, const double *params, double *out) {
    double model_max[4 * D];
    int64_t has_model = per >= 3;
    if (has_model && interval_maxima(m, per, regular, f, qd, qdd, sd, law_s, law_sd, b, nb, params, params[3],
                                     params[4], model_max) < 0)
        return -1;
    double *work = malloc(sizeof(double) * (size_t)(2 * (n > 1 ? n - 1 : 1)));
    if (!work) return -1;
    check_peaks(n, t, f, qd, qdd, 1, n, t, qdd, has_model, model_max, params + 5, params[10], out, out + 20,
                out + 25, out + 30, out + 50, work);
    free(work);
    return 0;
}

/* The re-check's positions before the turns (check_trajectory): grid.py's join_points of the nb
 * breakpoints bp (clipped to [0, length], sorted unique; a point `offset` before each interior
 * one more than 2 offset after its predecessor), and with more than two of those the midpoints
 * of their intervals (np.union1d of both).  out: room for 4 nb values; scratch: 4 nb.  Returns
 * the count, or -1 where numpy's way must be taken (breakpoints out of order after clipping, a
 * NaN or a negative zero). */
int64_t check_points(int64_t nb, const double *bp, double length, double offset, double *out, double *scratch) {
    double *b = scratch, *joins = scratch + nb, *jp = scratch + 2 * nb;
    int64_t n = 0;
    for (int64_t i = 0; i < nb; i++) {
        double v = np_clip(bp[i], 0.0, length);
        if (!plain(v) || (n && v < b[n - 1])) return -1;
        if (n == 0 || v != b[n - 1]) b[n++] = v;
    }
    int64_t nj = 0;
    for (int64_t j = 1; j + 1 < n; j++)
        if (b[j] - b[j - 1] > 2 * offset) joins[nj++] = b[j] - offset;
    int64_t np_ = merge_unique(b, n, joins, nj, jp);
    if (np_ < 0) return -1;
    if (np_ <= 2) {
        for (int64_t i = 0; i < np_; i++) out[i] = jp[i];
        return np_;
    }
    double *mids = scratch;  /* (b and joins are done with) */
    for (int64_t k = 0; k + 1 < np_; k++) mids[k] = 0.5 * (jp[k + 1] + jp[k]);
    return merge_unique(jp, np_, mids, np_ - 1, out);
}

/* ---- a window re-check in one call (check.py: _check_window_at_once) ----
 * The five calls above and, between them, what check.py asks of other compiled code: the path's
 * tip and its derivatives (path_kernel.c's path_evaluate on a SubPath view), the poses
 * (path_kernel.c's pose_from_tip), the drive states (the CasADi Function's pairs code,
 * speedopt.numeric.pairs_source) and numpy's arccos of the turns' dot products (libm's acos,
 * used only after check.py found it equal to numpy's on this machine: acos_probe).  Those are
 * passed by address, so each value is the one the separate calls give. */

typedef int (*path_evaluate_fn)(const void *t, int64_t n, const double *s, int64_t sub, double sub_s0,
                                double sub_len, double inside, int64_t derivatives, double *o0, double *o1, double *o2);
typedef void (*pose_from_tip_fn)(int64_t n, const double *nozzle, int64_t norders, const double *t0, const double *t1,
                                 const double *t2, double *p0, double *p1, double *p2);
typedef int (*pairs_fn)(int64_t n, const double *const *in, const int64_t *in_width, double *const *out,
                        const int64_t *out_width);

/* acos as window_check takes it (numpy's own loop, numpy_loops.c), for check.py's once-per-process
 * comparison with numpy's arccos */
void acos_probe(int64_t n, const double *x, double *out) {
    np_unary_many(NP_ARCCOS, x, out, n);
}

/* one workspace per thread, kept between calls (a window's arrays are some 100 kB: no fresh
 * pages each time) */
static __thread double *window_ws = NULL;
static __thread size_t window_ws_size = 0;
static double *window_workspace(size_t n) {
    if (n > window_ws_size) {  /* (realloc: what the first values hold stays) */
        double *grown = realloc(window_ws, n * sizeof(double));
        if (!grown) return NULL;
        window_ws = grown;
        window_ws_size = n;
    }
    return window_ws;
}

/* np.searchsorted on a sorted array without NaN */
static int64_t search_sorted(const double *a, int64_t n, double v, int right) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (right ? !(v < a[mid]) : a[mid] < v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* _check_grid_window of a grid law on a SubPath view [s0, s0 + length] of a path with a kernel
 * table (path_kernel.c's path_table), in one call.
 * Breakpoints: cut = 1: the view's from its parent's (bp, nbp sorted, no NaN; windows.py's
 * _KeptPath.breakpoints: [0, those strictly inside (s0, s1) less s0, length], unique); cut = 0:
 * bp are the view's own.  inside: where the view's end derivatives are taken (SubPath).
 * The law: law_s, law_sd, law_t (m + 1), law_sdd (m), duration, per samples per interval.  The
 * solve's grid: grid_s (gn; -1: none) and its tip, pose and pose derivatives (rows from 0).
 * io: the drive Function's output widths (nout of them: io[0..nout)), then the output indices
 * of f, qd, qdd.  params (15): CHECK_OFFSET, CHECK_TURN, then window_verdicts' 11 params, then
 * the extra room's factor and constant (window_samples' cap) as doubles.
 * out (54): window_verdicts' 52, then the number of samples and of samples evaluated on the path.
 * Returns 0 (no limit exceeded), 1 (one is: the caller takes the separate steps for the
 * violations' places) or -1 where numpy's way (or the separate calls) must be taken. */
int64_t window_check(int64_t cut, int64_t nbp, const double *bp, double s0, double s1, double length,
                     double inside, const void *table, const void *path_eval_p, const void *pose_p,
                     const double *nozzle, int64_t m, int64_t per, const double *law_s, const double *law_sd,
                     const double *law_t, const double *law_sdd, double duration, int64_t gn,
                     const double *grid_s, const double *g_tip, const double *g_p, const double *g_dp,
                     const double *g_ddp, const void *pairs_p, int64_t nout, const int64_t *io,
                     const double *params, double *out) {
    path_evaluate_fn path_eval = (path_evaluate_fn)path_eval_p;
    pose_from_tip_fn poses = (pose_from_tip_fn)pose_p;
    pairs_fn drives = (pairs_fn)pairs_p;
    const int64_t derivatives = length > 0;
    /* the view's breakpoints */
    int64_t lo = 0, hi = 0, nb_room = cut ? 2 : nbp;
    if (cut) {
        lo = search_sorted(bp, nbp, s0, 1);
        hi = search_sorted(bp, nbp, s1, 0);
        if (hi > lo) nb_room += hi - lo;
    }
    double *b = window_workspace((size_t)(9 * nb_room + 8));
    if (!b) return -1;
    int64_t nb = 0;
    if (cut) {
        b[nb++] = 0.0;
        for (int64_t i = lo; i < hi; i++) {
            double v = bp[i] - s0;
            if (v != b[nb - 1]) b[nb++] = v;
        }
        if (length != b[nb - 1]) b[nb++] = length;
        for (int64_t i = 1; i < nb; i++)
            if (!(b[i] > b[i - 1])) return -1;  /* (not np.unique's order: cannot happen for a sorted parent) */
    } else {
        for (int64_t i = 0; i < nbp; i++) b[i] = bp[i];
        nb = nbp;
    }
    /* join points and midpoints (4 nb), scratch (4 nb) */
    double *at_s = b + nb_room;
    int64_t na = check_points(nb, b, length, params[0], at_s, at_s + 4 * nb_room);
    if (na < 0) return -1;
    /* the directions and turns */
    const double cap_a = params[13], cap_b = params[14];
    int64_t cap = (int64_t)cap_a * na + (int64_t)cap_b;
    const int64_t nc = m * per + 1;
    for (int attempt = 0; attempt < 2; attempt++) {
        const int64_t size = nc + na + cap;
        /* floats: b (nb_room), at_s (8 nb_room), dirs, unit (4 na each), dots, flat, turn (na each),
         * refined, at_t (na + cap each), check (nc), times, s, sd, sdd, s_others (size each), then
         * e0, e1, e2, ep0, ep1, ep2, tip, p, pd, pdd (4 size each), the drives' outputs, the ints */
        int64_t width = 0;
        for (int64_t j = 0; j < nout; j++) width += io[j];
        size_t floats = (size_t)(9 * nb_room + 8 + 11 * na + 3 + 2 * (na + cap) + nc + 5 * size + 40 * size
                                 + width * size);
        size_t ints = (size_t)(size + m + nc + 3);
        double *w = window_workspace(floats + ints);
        if (!w) return -1;
        b = w;
        at_s = b + nb_room;
        double *dirs = at_s + 8 * nb_room, *unit = dirs + 4 * na, *dots = unit + 4 * na, *flat = dots + na + 1;
        double *turn = flat + na + 1, *refined = turn + na + 1, *at_t = refined + na + cap, *check = at_t + na + cap;
        double *times = check + nc, *s = times + size, *sd = s + size, *sdd = sd + size, *s_others = sdd + size;
        double *e0 = s_others + size, *e1 = e0 + 4 * size, *e2 = e1 + 4 * size;
        double *ep0 = e2 + 4 * size, *ep1 = ep0 + 4 * size, *ep2 = ep1 + 4 * size;
        double *tip = ep2 + 4 * size, *p = tip + 4 * size, *pd = p + 4 * size, *pdd = pd + 4 * size;
        double *dout = pdd + 4 * size;
        int64_t *iw = (int64_t *)(dout + width * size);
        int64_t *others = iw, *rows = others + size, *regular = rows + m, *known = regular + nc, *cnt = known + 1;
        if (na > 1) {
            if (path_eval(table, na, at_s, 1, s0, length, inside, derivatives, NULL, dirs, NULL) != 0) return -1;
            turn_dots(na, dirs, unit, dots, flat);
            np_unary_many(NP_ARCCOS, dots, turn, na - 1);
        } else {
            turn[0] = np_acos(0.0);
            flat[0] = 1.0;
        }
        int64_t n = window_samples(na, at_s, turn, flat, params[1], cap, refined, m, per, law_s, law_sd, law_t,
                                   law_sdd, duration, check, at_t, times, regular, s, sd, sdd, gn, grid_s, rows,
                                   known, others, s_others, cnt);
        if (n == -2) {
            cap = cnt[0];
            continue;
        }
        if (n < 0) return -1;
        int64_t no = cnt[1];
        if (no) {
            if (path_eval(table, no, s_others, 1, s0, length, inside, derivatives, e0, e1, e2) != 0) return -1;
            poses(no, nozzle, 3, e0, e1, e2, ep0, ep1, ep2);
        }
        int64_t nr = known[0] ? m : 0;
        window_states(n, nr, rows, e0, ep0, ep1, ep2, g_tip, g_p, g_dp, g_ddp, sd, sdd, tip, p, pd, pdd);
        const double *in[3] = {p, pd, pdd};
        const int64_t in_width[3] = {4, 4, 4};
        double *outs[16];
        if (nout > 16) return -1;
        double *o = dout;
        for (int64_t j = 0; j < nout; j++) {
            outs[j] = o;
            o += io[j] * n;
        }
        if (drives(n, in, in_width, outs, io) != 0) return -1;
        const double *f = outs[io[nout]], *qd = outs[io[nout + 1]], *qdd = outs[io[nout + 2]];
        if (window_verdicts(n, m, per, regular, times, f, qd, qdd, sd, law_s, law_sd, b, nb, params + 2, out) < 0)
            return -1;
        out[52] = (double)n;
        out[53] = (double)no;
        for (int i = 0; i < 4 * D; i++)  /* the limits with a bound (params[7..10] not NaN) */
            if (out[30 + i] != 0.0 && params[2 + 5 + i / D] == params[2 + 5 + i / D]) return 1;
        return 0;
    }
    return -1;
}

/* ---- a grid law's tables (laws.py: GridLaw.__init__) ----
 * From the grid s and the speeds sd (n >= 2 points; sd already np.maximum(sd, 0.0), which numpy
 * does: its rule for signed zeros is its own): dt = 2 ds / (sd_k + sd_k+1), t = [0, cumsum(dt)]
 * (numpy's running sum), sdd = (sd_k+1^2 - sd_k^2) / (2 ds), ds = np.diff(s).  Returns 0, or
 * 1 + k for the first interval k whose speeds sum to <= 0 (GridLaw's error; nothing written). */
int64_t grid_law(int64_t n, const double *s, const double *sd, double *dt, double *t, double *sdd) {
    for (int64_t k = 0; k + 1 < n; k++)
        if (sd[k] + sd[k + 1] <= 0) return 1 + k;
    t[0] = 0.0;
    for (int64_t k = 0; k + 1 < n; k++) {
        double ds = s[k + 1] - s[k], twice = 2 * ds;
        dt[k] = twice / (sd[k] + sd[k + 1]);
        t[k + 1] = k ? t[k] + dt[k] : dt[k];
        sdd[k] = (sd[k + 1] * sd[k + 1] - sd[k] * sd[k]) / twice;
    }
    return 0;
}

/* ---- a window's solved stretch (windows.py: WindowedTiming._hints, _FastSubPath) ----
 * The stretch [s0, s1] of a path (s1 as asked; length: the SubPath's, its end clipped to the
 * path's): its joins and grid points (local s).  bp (nbp, sorted, no NaN): the path's
 * breakpoints; those in (s0, s1) less s0 come between 0 and length as the joins.  Hints: per
 * move touching the stretch (iv: niv move intervals (start, end) rows, both columns sorted) its
 * per points iv0 + (iv1 - iv0) (j / (per + 1)), and the cap ends ce (nce) inside (s0, s1), less
 * s0, those in (0, s1 - s0) and (0, length) kept, sorted (numpy's order) and unique, dropped
 * within min_gap of a join, then within min_gap of the previous one left (not the first);
 * points = np.unique of joins and hints.  joins, points: room for nbp + 2 and nbp + 2 + room;
 * scratch: room values.  cut (2): the numbers of joins and of points.  Returns 0, -2 where the
 * hints need more room than `room` (their number in cut[0]), or -1 where numpy's way is taken
 * (the joins out of order). */
static void move_range(int64_t niv, const double *iv, double s0, double s1, int64_t per, int64_t *lo, int64_t *hi) {
    *lo = *hi = 0;
    if (per <= 0 || niv <= 0) return;
    int64_t a = 0, b = niv;  /* iv[:, 1].searchsorted(s0, "right") */
    while (a < b) { int64_t mid = a + (b - a) / 2; if (!(s0 < iv[2 * mid + 1])) a = mid + 1; else b = mid; }
    *lo = a;
    a = 0; b = niv;  /* iv[:, 0].searchsorted(s1, "left") */
    while (a < b) { int64_t mid = a + (b - a) / 2; if (iv[2 * mid] < s1) a = mid + 1; else b = mid; }
    *hi = a;
}

int64_t window_points(int64_t nbp, const double *bp, double s0, double s1, double length, int64_t niv,
                      const double *iv, int64_t per, int64_t nce, const double *ce, double min_gap, int64_t room,
                      double *joins, double *points, double *scratch, int64_t *cut) {
    const double hint_end = s1 - s0;
    int64_t lo, hi;
    move_range(niv, iv, s0, s1, per, &lo, &hi);
    int64_t need = (hi > lo ? (hi - lo) * per : 0) + nce;
    if (need > room) { cut[0] = need; return -2; }
    int64_t a = search_sorted(bp, nbp, s0, 1), b = search_sorted(bp, nbp, s1, 0);
    int64_t nj = 0;
    joins[nj++] = 0.0;
    for (int64_t i = a; i < b; i++) joins[nj++] = bp[i] - s0;
    joins[nj++] = length;
    for (int64_t i = 1; i < nj; i++)
        if (np_less(joins[i], joins[i - 1])) return -1;
    double *h = scratch;
    int64_t nh = 0;
    for (int64_t k = lo; k < hi; k++) {
        double start = iv[2 * k], span = iv[2 * k + 1] - iv[2 * k];
        for (int64_t j = 0; j < per; j++) {
            double v = (start + span * ((double)(j + 1) / (double)(per + 1))) - s0;
            if (v > 0 && v < hint_end && v < length) h[nh++] = v;
        }
    }
    for (int64_t k = 0; k < nce; k++) {
        double e = ce[k];
        if (e > s0 && e < s1) {
            double v = e - s0;
            if (v > 0 && v < hint_end && v < length) h[nh++] = v;
        }
    }
    /* sorted (insertion: the hints come nearly sorted; positive finite values, so any sort gives
     * numpy's order), equal values once */
    for (int64_t i = 1; i < nh; i++) {
        double v = h[i];
        int64_t j = i;
        while (j > 0 && h[j - 1] > v) { h[j] = h[j - 1]; j--; }
        h[j] = v;
    }
    int64_t nu = 0;
    for (int64_t i = 0; i < nh; i++)
        if (nu == 0 || h[i] != h[nu - 1]) h[nu++] = h[i];
    int64_t nf = 0;  /* away from the joins */
    for (int64_t i = 0; i < nu; i++) {
        int64_t j = search_sorted(joins, nj, h[i], 0);
        j = j < 1 ? 1 : (j > nj - 1 ? nj - 1 : j);
        double near = np_minimum(fabs(h[i] - joins[j - 1]), fabs(joins[j] - h[i]));
        if (near > min_gap) h[nf++] = h[i];
    }
    int64_t nk = 0;  /* away from the previous hint left */
    double prev = 0.0;
    for (int64_t i = 0; i < nf; i++) {
        double v = h[i];
        if (i == 0 || v - prev > min_gap) h[nk++] = v;
        prev = v;
    }
    int64_t np_ = 0, x = 0, y = 0;  /* np.unique of both: their merge, equal values once */
    while (x < nj || y < nk) {
        double v = (y >= nk || (x < nj && joins[x] <= h[y])) ? joins[x++] : h[y++];
        if (np_ == 0 || v != points[np_ - 1]) points[np_++] = v;
    }
    cut[0] = nj;
    cut[1] = np_;
    return 0;
}
