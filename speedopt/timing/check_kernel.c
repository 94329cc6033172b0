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

/* np.searchsorted(b, v, "left") and "right" on a sorted b of n values */
static int64_t search_left(const double *b, int64_t n, double v) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (np_less(b[mid], v)) lo = mid + 1; else hi = mid;
    }
    return lo;
}
static int64_t search_right(const double *b, int64_t n, double v) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (np_less(v, b[mid])) hi = mid; else lo = mid + 1;
    }
    return lo;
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
 * each limit's largest peak over the intervals per drive (NaN-propagating, as column_max). */
void interval_peaks(int64_t m, int64_t per, const int64_t *regular, const double *f, const double *qd,
                    const double *qdd, const double *sd, const double *law_s, const double *law_sd,
                    const double *b, int64_t nb, const double *x, double rest, double visc,
                    double *peak, double *frac, double *model_max) {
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
        int no_break = search_left(b, nb, s1 - eps) <= search_right(b, nb, s0 + eps);
        double v2a = law_sd[k] * law_sd[k], v2b = law_sd[k + 1] * law_sd[k + 1];
        double dv2 = v2b - v2a;
        double sd0 = sd[c0], sd1 = sd[c1], sd2 = sd[c2];
        for (int d = 0; d < D; d++) {
            double way = np_sign(qd[c0 * D + d]);
            double slowest = way * qd[end * D + d];
            for (int64_t j = 0; j < per; j++) slowest = np_minimum(slowest, way * qd[row[j] * D + d]);
            int smooth = (slowest > rest) && no_break;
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
                int64_t o = (k * 4 + l) * D + d;
                double v = smooth ? np_maximum(inside[l], at_end[l]) : 0.0;
                peak[o] = v;
                frac[o] = inside[l] > at_end[l] ? where[l] : 1.0;
                model_max[l * D + d] = reduce_max(model_max[l * D + d], v);
            }
        }
    }
}

/* check_samples' sampled peaks over n samples: out (5 limits, 4 drives) = the largest |f|,
 * |f qd|, |qd|, |qdd| and (n > 1) |jerk| per drive, jerk as check.py's jerk_by_differences
 * (0 where two samples share a time). */
void sample_peaks(int64_t n, const double *t, const double *f, const double *qd, const double *qdd,
                  double *out) {
    for (int d = 0; d < D; d++) {
        double mf = fabs(f[d]), mp = fabs(f[d] * qd[d]), mv = fabs(qd[d]), ma = fabs(qdd[d]), mj = -INFINITY;
        for (int64_t i = 1; i < n; i++) {
            int64_t o = i * D + d;
            mf = reduce_max(mf, fabs(f[o]));
            mp = reduce_max(mp, fabs(f[o] * qd[o]));
            mv = reduce_max(mv, fabs(qd[o]));
            ma = reduce_max(ma, fabs(qdd[o]));
            double dt = t[i] - t[i - 1];
            double j = (qdd[o] - qdd[o - D]) / dt;
            mj = reduce_max(mj, fabs(dt > 0 ? j : 0.0));
        }
        out[0 * D + d] = mf;
        out[1 * D + d] = mp;
        out[2 * D + d] = mv;
        out[3 * D + d] = ma;
        out[4 * D + d] = mj;
    }
}
