/* Compiled bisections of many travels' time scalings (speedopt.timing.travel).

   The loop form of _ScaledProfiles.largest_scales / ok / _KeptSamples, which stay the reference
   and the fallback: the same candidates lam of every travel's bisection, each judged with the
   same floating-point operations in the same order (build without -ffast-math and with
   -ffp-contract=off), so the same verdicts and the same results.

   numpy's tanh is not libm's on every processor (it has SIMD versions of its own), so this code
   never calls tanh: travel_advance collects the arguments x = lam qd1 / sign_velocity_scale
   whose tanh is not +-1 (|x| < TANH_ONE, or NaN) in xbuf; the caller puts np.tanh of them in
   tbuf, and the next call reads them back in the same order.

   Per travel: stage 0 (its first candidate, lam = 1, pending), 1 (halving hi), 2 (bisecting),
   3 (done: lo is the result), 4 (infeasible: failed_hi).  Samples (rows of the (N, 4) arrays)
   of travel i are rows edges[i]..edges[i+1]; the rows that may bind (see travel_prune) are
   kept, compacted, in rows[edges[i] .. edges[i] + kept[i]).
*/

#include <math.h>

#define FORCE 1
#define POWER 2
#define VELOCITY 4
#define ACCELERATION 8
#define JERK 16

typedef struct {
    const double *rigid0, *rigid_step, *a, *b, *c, *qd1;  /* (N, 4) each */
    const long *edges;                                     /* (n + 1,) */
    const double *qd_peak, *qdd_peak, *jerk1;              /* (n,) */
    double coulomb, normal_coefficient, viscous, sign_scale, eps2, tanh_one, tol, min_scale;
    double force, power, velocity, acceleration, jerk;
    long which;                                            /* FORCE | POWER | ... : the limits set */
} Profiles;

static double np_max0(double x) { return (x >= 0.0 || isnan(x)) ? x : 0.0; }  /* np.maximum(x, 0.0) */
static double dmax(double x, double y) { return (x >= y || isnan(x)) ? x : y; }   /* np.maximum */

/* _KeptSamples' bound of one sample under scales up to h (h = 1: lam in [0, 1]): 1 if some drive
   may reach the force or power limit (or is not finite); *finite = 0 where a bound is not. */
static int may_bind(const Profiles *P, long row, double h, int *finite)
{
    double h2 = h * h;
    int bind = 0;
    for (int d = 0; d < 4; d++) {
        long k = 4 * row + d;
        double r0 = P->rigid0[k], step = P->rigid_step[k], a = P->a[k], b = P->b[k], c = P->c[k];
        double size = fabs(r0) + fabs(step);
        double rigid = dmax(fabs(r0), fabs(r0 + h2 * step)) + 1e-12 * size;
        double n2 = ((a + np_max0(b) * h2) + np_max0(c) * (h2 * h2)) + 1e-12 * ((fabs(a) + fabs(b)) + fabs(c));
        double mag = fabs(P->coulomb) + fabs(P->normal_coefficient) * sqrt(np_max0(n2) + P->eps2);
        double qd = fabs(P->qd1[k]) * h;
        double f = ((rigid + mag) + fabs(P->viscous) * qd) * (1.0 + 1e-9);
        int safe = isfinite(f);
        if (!safe)
            *finite = 0;
        if ((P->which & FORCE) && !(f < P->force))
            safe = 0;
        if ((P->which & POWER) && !(f * qd < P->power))
            safe = 0;
        if (!safe)
            bind = 1;
    }
    return bind;
}

/* may_bind with the four drives as the lanes of AVX2 vectors, where the processor has them
   (travel_vectors): each lane does the scalar code's operations in its order, rounding as it does
   (IEEE sqrt, no fused multiply-adds), numpy's NaN rules as blends; the scalar code is the
   reference and the tests compare the two bit for bit. */
#if defined(__x86_64__) || defined(__i386__)
#define TRAVEL_VECTORS 1
#include <immintrin.h>
#define VEC_FN static __attribute__((target("avx2")))

VEC_FN __m256d vec_abs(__m256d x) { return _mm256_and_pd(x, _mm256_castsi256_pd(_mm256_set1_epi64x(0x7fffffffffffffffLL))); }
/* np.maximum(x, y): x where x >= y or x is NaN, else y */
VEC_FN __m256d vec_max(__m256d x, __m256d y)
{
    __m256d keep = _mm256_or_pd(_mm256_cmp_pd(x, y, _CMP_GE_OQ), _mm256_cmp_pd(x, x, _CMP_UNORD_Q));
    return _mm256_blendv_pd(y, x, keep);
}

VEC_FN int may_bind_vector(const Profiles *P, long row, double h, int *finite)
{
    long k = 4 * row;
    __m256d h2 = _mm256_set1_pd(h * h), zero = _mm256_setzero_pd(), tiny = _mm256_set1_pd(1e-12);
    __m256d r0 = _mm256_loadu_pd(P->rigid0 + k), step = _mm256_loadu_pd(P->rigid_step + k);
    __m256d a = _mm256_loadu_pd(P->a + k), b = _mm256_loadu_pd(P->b + k), c = _mm256_loadu_pd(P->c + k);
    __m256d size = _mm256_add_pd(vec_abs(r0), vec_abs(step));
    __m256d rigid = _mm256_add_pd(vec_max(vec_abs(r0), vec_abs(_mm256_add_pd(r0, _mm256_mul_pd(h2, step)))),
                                  _mm256_mul_pd(tiny, size));
    __m256d n2 = _mm256_add_pd(_mm256_add_pd(a, _mm256_mul_pd(vec_max(b, zero), h2)),
                               _mm256_mul_pd(vec_max(c, zero), _mm256_mul_pd(h2, h2)));
    n2 = _mm256_add_pd(n2, _mm256_mul_pd(tiny, _mm256_add_pd(_mm256_add_pd(vec_abs(a), vec_abs(b)), vec_abs(c))));
    __m256d root = _mm256_sqrt_pd(_mm256_add_pd(vec_max(n2, zero), _mm256_set1_pd(P->eps2)));
    __m256d mag = _mm256_add_pd(_mm256_set1_pd(fabs(P->coulomb)),
                                _mm256_mul_pd(_mm256_set1_pd(fabs(P->normal_coefficient)), root));
    __m256d qd = _mm256_mul_pd(vec_abs(_mm256_loadu_pd(P->qd1 + k)), _mm256_set1_pd(h));
    __m256d f = _mm256_add_pd(_mm256_add_pd(rigid, mag), _mm256_mul_pd(_mm256_set1_pd(fabs(P->viscous)), qd));
    f = _mm256_mul_pd(f, _mm256_set1_pd(1.0 + 1e-9));
    __m256d fin = _mm256_cmp_pd(_mm256_sub_pd(f, f), zero, _CMP_EQ_OQ);  /* isfinite */
    __m256d safe = fin;
    if (P->which & FORCE)
        safe = _mm256_and_pd(safe, _mm256_cmp_pd(f, _mm256_set1_pd(P->force), _CMP_LT_OQ));
    if (P->which & POWER)
        safe = _mm256_and_pd(safe, _mm256_cmp_pd(_mm256_mul_pd(f, qd), _mm256_set1_pd(P->power), _CMP_LT_OQ));
    if (_mm256_movemask_pd(fin) != 15)
        *finite = 0;
    return _mm256_movemask_pd(safe) != 15;
}
#else
#define TRAVEL_VECTORS 0
#endif

static int vector_level = -1;  /* -1: not chosen yet; 0: scalar; 1: AVX2 vectors */

/* The prunes' code: want < 0 the default (the AVX2 vectors where the processor has them), 0 the
   scalar code, 1 the vectors where the processor has them.  Returns the one in effect (0 or 1). */
int travel_vectors(int want)
{
    vector_level = vector_choice(want, TRAVEL_VECTORS);
    return vector_level;
}

/* Keep, of travel i's kept rows, those that may bind at scales up to h; finite[i]: every kept
   row's bound is finite (then no force or power of a candidate is NaN). */
static void prune(const Profiles *P, long i, double h, long *rows, long *kept, unsigned char *finite)
{
    long base = P->edges[i], m = 0;
    int fin = 1;
    if (vector_level < 0)
        travel_vectors(-1);
    if (h > 0.0) {
        for (long r = 0; r < kept[i]; r++) {
            long row = rows[base + r];
#if TRAVEL_VECTORS
            int binds = vector_level > 0 ? may_bind_vector(P, row, h, &fin) : may_bind(P, row, h, &fin);
#else
            int binds = may_bind(P, row, h, &fin);
#endif
            if (binds)
                rows[base + m++] = row;
        }
    }
    kept[i] = m;
    finite[i] = (unsigned char)fin;
}

void travel_prune(long n, const double *rigid0, const double *rigid_step, const double *a, const double *b,
                  const double *c, const double *qd1, const long *edges, double coulomb, double normal_coefficient,
                  double viscous, double eps2, double force, double power, long which, long *rows, long *kept,
                  unsigned char *finite)
{
    Profiles P = {rigid0, rigid_step, a, b, c, qd1, edges, 0, 0, 0, coulomb, normal_coefficient, viscous, 1.0, eps2,
                  0.0, 0.0, 0.0, force, power, 0.0, 0.0, 0.0, which};
    for (long i = 0; i < n; i++) {
        kept[i] = edges[i + 1] - edges[i];
        for (long r = 0; r < kept[i]; r++)
            rows[edges[i] + r] = edges[i] + r;
        prune(&P, i, 1.0, rows, kept, finite);
    }
}

/* The tanh arguments of one sample's four drives at scale lam that are not saturated, written
   to xbuf at *t on. */
static void arguments(const Profiles *P, long row, double lam, double *xbuf, long *t)
{
    for (int d = 0; d < 4; d++) {
        double x = lam * P->qd1[4 * row + d] / P->sign_scale;
        if (!(fabs(x) >= P->tanh_one))
            xbuf[(*t)++] = x;
    }
}

/* One sample's four drive forces at scale lam (ok's arithmetic), the tanh values that are not
   +-1 read from tbuf at *t on (in the order arguments wrote their arguments). */
static void forces(const Profiles *P, long row, double lam, double l2, const double *tbuf, long *t, double *f,
                   double *qd)
{
    for (int d = 0; d < 4; d++) {
        long k = 4 * row + d;
        double fr = l2 * P->rigid_step[k] + P->rigid0[k];
        double mag = ((l2 * P->c[k] + P->b[k]) * l2) + P->a[k];
        mag = np_max0(mag) + P->eps2;
        mag = sqrt(mag) * P->normal_coefficient + P->coulomb;
        double v = lam * P->qd1[k];
        double x = v / P->sign_scale;
        double sign = fabs(x) >= P->tanh_one ? copysign(1.0, x) : tbuf[(*t)++];
        sign *= mag;
        fr += sign;
        fr += P->viscous * v;
        f[d] = fr;
        qd[d] = v;
    }
}

/* The verdict of travel i's pending candidate lam on its force and power (1: within). */
static int forces_ok(const Profiles *P, long i, double lam, const long *rows, const long *kept,
                     const unsigned char *finite, const double *tbuf, long t)
{
    double l2 = lam * lam, f[4], qd[4];
    double peak_f = 0.0, peak_p = 0.0;
    int nan_f = 0, nan_p = 0, over_f = 0, over_p = 0;
    long base = P->edges[i];
    for (long r = 0; r < kept[i]; r++) {
        forces(P, rows[base + r], lam, l2, tbuf, &t, f, qd);
        for (int d = 0; d < 4; d++) {
            double af = fabs(f[d]), ap = fabs(f[d] * qd[d]);
            if (isnan(af)) nan_f = 1; else if (af > peak_f) peak_f = af;
            if (isnan(ap)) nan_p = 1; else if (ap > peak_p) peak_p = ap;
        }
        over_f = (P->which & FORCE) && peak_f > P->force;
        over_p = (P->which & POWER) && peak_p > P->power;
        if (finite[i] && (over_f || over_p))
            return 0;  /* no NaN can follow: the peak is above a limit */
    }
    /* numpy's maxima propagate NaN, and NaN > limit is false */
    return !((over_f && !nan_f) || (over_p && !nan_p));
}

#if TRAVEL_VECTORS
/* forces_ok with the four drives as AVX2 lanes (see may_bind_vector): the same forces; each
   lane keeps its drives' largest |f| and |f qd| (NaN aside) and whether one was NaN, and the
   largest of the lanes is the scalar code's running peak (a maximum is exact in any order). */
VEC_FN int forces_ok_vector(const Profiles *P, long i, double lam, const long *rows, const long *kept,
                            const unsigned char *finite, const double *tbuf, long t)
{
    double l2 = lam * lam;
    __m256d L2 = _mm256_set1_pd(l2), LAM = _mm256_set1_pd(lam), zero = _mm256_setzero_pd();
    __m256d eps2 = _mm256_set1_pd(P->eps2), nc = _mm256_set1_pd(P->normal_coefficient);
    __m256d coulomb = _mm256_set1_pd(P->coulomb), viscous = _mm256_set1_pd(P->viscous);
    __m256d scale = _mm256_set1_pd(P->sign_scale);
    __m256d peak_f = zero, peak_p = zero, nan_f = zero, nan_p = zero;
    __m256d force = _mm256_set1_pd(P->force), power = _mm256_set1_pd(P->power);
    int check_f = (P->which & FORCE) != 0, check_p = (P->which & POWER) != 0;
    long base = P->edges[i];
    double x[4], sign[4];
    for (long r = 0; r < kept[i]; r++) {
        long k = 4 * rows[base + r];
        __m256d fr = _mm256_add_pd(_mm256_mul_pd(L2, _mm256_loadu_pd(P->rigid_step + k)), _mm256_loadu_pd(P->rigid0 + k));
        __m256d mag = _mm256_add_pd(_mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(L2, _mm256_loadu_pd(P->c + k)),
                                                                _mm256_loadu_pd(P->b + k)), L2),
                                    _mm256_loadu_pd(P->a + k));
        mag = _mm256_add_pd(vec_max(mag, zero), eps2);
        mag = _mm256_add_pd(_mm256_mul_pd(_mm256_sqrt_pd(mag), nc), coulomb);
        __m256d v = _mm256_mul_pd(LAM, _mm256_loadu_pd(P->qd1 + k));
        _mm256_storeu_pd(x, _mm256_div_pd(v, scale));
        for (int d = 0; d < 4; d++)  /* (the drives' tanh values in the order arguments wrote them) */
            sign[d] = fabs(x[d]) >= P->tanh_one ? copysign(1.0, x[d]) : tbuf[t++];
        fr = _mm256_add_pd(fr, _mm256_mul_pd(_mm256_loadu_pd(sign), mag));
        fr = _mm256_add_pd(fr, _mm256_mul_pd(viscous, v));
        __m256d af = vec_abs(fr), ap = vec_abs(_mm256_mul_pd(fr, v));
        nan_f = _mm256_or_pd(nan_f, _mm256_cmp_pd(af, af, _CMP_UNORD_Q));
        nan_p = _mm256_or_pd(nan_p, _mm256_cmp_pd(ap, ap, _CMP_UNORD_Q));
        peak_f = _mm256_blendv_pd(peak_f, af, _mm256_cmp_pd(af, peak_f, _CMP_GT_OQ));
        peak_p = _mm256_blendv_pd(peak_p, ap, _mm256_cmp_pd(ap, peak_p, _CMP_GT_OQ));
        if (finite[i]) {
            int over_f = check_f && _mm256_movemask_pd(_mm256_cmp_pd(peak_f, force, _CMP_GT_OQ));
            int over_p = check_p && _mm256_movemask_pd(_mm256_cmp_pd(peak_p, power, _CMP_GT_OQ));
            if (over_f || over_p)
                return 0;  /* no NaN can follow: the peak is above a limit */
        }
    }
    int over_f = check_f && _mm256_movemask_pd(_mm256_cmp_pd(peak_f, force, _CMP_GT_OQ));
    int over_p = check_p && _mm256_movemask_pd(_mm256_cmp_pd(peak_p, power, _CMP_GT_OQ));
    int any_nan_f = _mm256_movemask_pd(nan_f) != 0, any_nan_p = _mm256_movemask_pd(nan_p) != 0;
    /* numpy's maxima propagate NaN, and NaN > limit is false */
    return !((over_f && !any_nan_f) || (over_p && !any_nan_p));
}
#endif

/* The scalar checks of ok at lam (1: within). */
static int scalars_ok(const Profiles *P, long i, double lam)
{
    double l2 = lam * lam;
    if ((P->which & VELOCITY) && lam * P->qd_peak[i] > P->velocity)
        return 0;
    if ((P->which & ACCELERATION) && l2 * P->qdd_peak[i] > P->acceleration)
        return 0;
    volatile double three = 3.0;  /* (lam**3 as Python computes it: libm's pow, never x*x*x) */
    if ((P->which & JERK) && P->jerk1[i] * pow(lam, three) > P->jerk)
        return 0;
    return 1;
}

/* One step of every travel's bisection: the pending candidates judged (their tanh values in
   tbuf), the state moved on, and the next candidates proposed: their scalar checks done and the
   tanh arguments of those that need the force and power checks written to xbuf.  Returns the
   number of tanh arguments written; out[0] = the candidates now pending. */
static long advance(long n, const double *rigid0, const double *rigid_step, const double *a, const double *b,
                    const double *c, const double *qd1, const long *edges, const double *qd_peak,
                    const double *qdd_peak, const double *jerk1, double coulomb, double normal_coefficient,
                    double viscous, double sign_scale, double eps2, double tanh_one, double tol, double min_scale,
                    double force, double power, double velocity, double acceleration, double jerk, long which,
                    long *rows, long *kept, unsigned char *finite, long *stage, double *lo, double *hi, double *lam,
                    long *pending, long *tstart, long *steps, double *failed_hi, double *xbuf, const double *tbuf,
                    long *out)
{
    Profiles P = {rigid0, rigid_step, a, b, c, qd1, edges, qd_peak, qdd_peak, jerk1, coulomb, normal_coefficient,
                  viscous, sign_scale, eps2, tanh_one, tol, min_scale, force, power, velocity, acceleration, jerk,
                  which};
    int checks_forces = (which & (FORCE | POWER)) != 0;
    long t = 0, waiting = 0;
    if (vector_level < 0)
        travel_vectors(-1);
    for (long i = 0; i < n; i++) {
        if (pending[i]) {  /* the verdict: 2 = failed a scalar check, 1 = force and power to check */
            int good = 0;
            if (pending[i] == 1) {
#if TRAVEL_VECTORS
                if (vector_level > 0)
                    good = forces_ok_vector(&P, i, lam[i], rows, kept, finite, tbuf, tstart[i]);
                else
#endif
                    good = forces_ok(&P, i, lam[i], rows, kept, finite, tbuf, tstart[i]);
            }
            if (pending[i] == 3)
                good = 1;  /* within the scalar checks, no force or power to check */
            pending[i] = 0;
            if (stage[i] == 0) {
                if (good) {
                    stage[i] = 3;
                    lo[i] = 1.0;
                } else {
                    stage[i] = 1;
                    lo[i] = 0.0;
                    hi[i] = 1.0;
                }
            } else if (stage[i] == 1) {
                if (good) {
                    lo[i] = hi[i];
                    hi[i] = 2 * hi[i] < 1.0 ? 2 * hi[i] : 1.0;  /* np.minimum(1.0, 2 hi) */
                    stage[i] = 2;
                }
            } else if (good) {
                lo[i] = lam[i];
            } else {
                hi[i] = lam[i];
            }
        }
        /* the next candidate */
        double cand;
        if (stage[i] == 0) {
            cand = 1.0;
        } else if (stage[i] == 1) {
            hi[i] *= 0.5;
            if (hi[i] < min_scale) {
                failed_hi[i] = hi[i];
                stage[i] = 4;
                continue;
            }
            cand = hi[i];
        } else if (stage[i] == 2) {
            if (!(hi[i] - lo[i] > tol * hi[i])) {
                stage[i] = 3;
                continue;
            }
            cand = 0.5 * (lo[i] + hi[i]);
        } else {
            continue;
        }
        lam[i] = cand;
        waiting++;
        if (stage[i] != 0) {  /* the samples that may bind at the candidates to come (as NARROW_AT) */
            steps[i]++;
            if (checks_forces && (steps[i] == 3 || steps[i] == 6)) {
                double top = stage[i] == 2 ? hi[i] : (2 * hi[i] < 1.0 ? 2 * hi[i] : 1.0);
                prune(&P, i, top, rows, kept, finite);
            }
        }
        if (!scalars_ok(&P, i, cand)) {
            pending[i] = 2;
            continue;
        }
        if (!checks_forces || kept[i] == 0) {
            pending[i] = 3;
            continue;
        }
        pending[i] = 1;
        tstart[i] = t;
        long base = edges[i];
        for (long r = 0; r < kept[i]; r++)
            arguments(&P, rows[base + r], cand, xbuf, &t);
    }
    out[0] = waiting;
    return t;
}

/* advance with its arrays' addresses in one table (one ctypes argument instead of 25: the
   caller steps many times per batch): rigid0, rigid_step, a, b, c, qd1, edges, qd_peak,
   qdd_peak, jerk1, rows, kept, finite, stage, lo, hi, lam, pending, tstart, steps, failed_hi,
   xbuf, tbuf, out; k: coulomb, normal_coefficient, viscous, sign_scale, eps2, tanh_one, tol,
   min_scale, force, power, velocity, acceleration, jerk. */
long travel_advance(long n, void *const *p, const double *k, long which)
{
    return advance(n, p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], k[0], k[1], k[2], k[3], k[4], k[5],
                   k[6], k[7], k[8], k[9], k[10], k[11], k[12], which, p[10], p[11], p[12], p[13], p[14], p[15],
                   p[16], p[17], p[18], p[19], p[20], p[21], p[22], p[23]);
}

/* np.clip(x, lo, hi) (NaN propagates) and np.minimum(x, y) */
static double np_clip(double x, double lo, double hi)
{
    double m = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(m) ? m : (m < hi ? m : hi);
}
static double np_min(double x, double y) { return (x <= y || isnan(x)) ? x : y; }

/* _law_states of straight lines of constant A under seven-phase ruckig laws (law i on line i):
   StackedLaws.check_times(n) (linspace(0, duration, n) and the clipped phase starts, sorted,
   repeats dropped), StackedLaws.state there, LineTable.states with the poses of
   LineTable.poses' per-line terms (r0: the nozzle's offset, dp / ddp: the pose's derivatives in
   s, one row per line).  Writes edges (n_laws + 1) and every sample's t, s, sd, sdd, tip, pose,
   pd, pdd; returns the number of samples, or -1 where some s is NaN (then numpy's code runs). */
long travel_states(long n_laws, long n, const double *t0, const double *p, const double *v, const double *a,
                   const double *j, const double *duration, const double *law_length, const double *c,
                   const double *dirs, const double *s0, const double *seg_length, const double *line_length,
                   double rotation_radius, const double *r0, const double *dp, const double *ddp, long *edges,
                   double *t, double *s, double *sd, double *sdd, double *tip, double *pose, double *pd, double *pdd)
{
    long m = 0;
    edges[0] = 0;
    for (long i = 0; i < n_laws; i++) {
        const double *st = t0 + 8 * i;
        double dur = duration[i], step = dur / (double)(n - 1);
        double starts[8];
        for (int q = 0; q < 8; q++)
            starts[q] = np_clip(st[q], 0.0, dur);
        /* merge the linspace (ascending) and the phase starts (ascending), dropping repeats */
        long first = m;
        int q = 0;
        for (long k = 0; k < n || q < 8;) {
            double y = 0.0;
            if (k < n) {
                y = k == n - 1 ? dur : (step == 0.0 ? ((double)k / (double)(n - 1)) * dur : (double)k * step);
            }
            double next;
            if (k < n && (q >= 8 || !(starts[q] < y))) {
                next = y;
                k++;
            } else {
                next = starts[q++];
            }
            if (m == first || next != t[m - 1])
                t[m++] = next;
        }
        edges[i + 1] = m;
        for (long r = first; r < m; r++) {
            double tt = np_clip(t[r], 0.0, dur);
            long k = -1;
            for (int col = 0; col < 8; col++)
                k += st[col] <= tt;
            k = k < 0 ? 0 : (k > 6 ? 6 : k);
            double d = tt - st[k];
            double pa = a[8 * i + k], pv = v[8 * i + k], pp = p[8 * i + k], pj = j[7 * i + k];
            double ss = pp + d * (pv + d * (pa / 2 + d * pj / 6));
            if (isnan(ss))
                return -1;
            ss = np_clip(ss, 0.0, law_length[i]);
            double v1 = pv + d * (pa + d * pj / 2), v2 = pa + d * pj;
            s[r] = ss;
            sd[r] = v1;
            sdd[r] = v2;
            double sc = np_clip(ss, 0.0, line_length[i]);
            double sl = np_min(sc - s0[i], seg_length[i]);
            double *o = tip + 4 * r, *ps = pose + 4 * r, *o1 = pd + 4 * r, *o2 = pdd + 4 * r;
            for (int col = 0; col < 4; col++)
                o[col] = (c[4 * i + col] + 0.0) + dirs[4 * i + col] * sl;
            o[3] /= rotation_radius;
            for (int col = 0; col < 4; col++) {
                ps[col] = col < 3 ? o[col] - r0[3 * i + col] : o[col];
                double d1 = dp[4 * i + col], d2 = ddp[4 * i + col];
                o1[col] = d1 * v1;
                o2[col] = d1 * v2 + d2 * (v1 * v1);
            }
        }
    }
    return m;
}

double travel_sum(const double *x, long n) { return 0.0 + np_pairwise_sum(x, n); }

/* Per group (rows edges[g]..edges[g+1] of the samples), what _checks reads of its samples: the
   peaks (numpy's maxima, NaN propagating) of |f|, |f qd|, |qd|, |qdd| and of the jerk by
   differences (_group_jerk: |diff qdd / diff t| where the time advances, 0 else and at a
   group's last sample), each (G, 4), and the energy and work (trapezoids of the positive and
   the net power summed over the drives, np.add.reduce of each group's).  Without f (NULL) only
   the peaks of |qd|, |qdd| and the jerk.  trap: scratch of N doubles. */
void travel_group_checks(long groups, const long *edges, const double *t, const double *f, const double *qd,
                         const double *qdd, double *peak_f, double *peak_p, double *peak_v, double *peak_a,
                         double *peak_j, double *energy, double *work, double *trap)
{
    for (long g = 0; g < groups; g++) {
        long a = edges[g], b = edges[g + 1];
        for (int d = 0; d < 4; d++) {
            double mf = 0.0, mp = 0.0, mv = 0.0, ma = 0.0, mj = 0.0;
            for (long i = a; i < b; i++) {
                long k = 4 * i + d;
                double v = fabs(qd[k]), acc = fabs(qdd[k]), j = 0.0;
                if (i + 1 < b) {
                    double dt = t[i + 1] - t[i];
                    double jj = (qdd[k + 4] - qdd[k]) / dt;
                    j = dt > 0 ? fabs(jj) : 0.0;
                }
                if (i == a) {
                    mv = v, ma = acc, mj = j;
                } else {
                    mv = dmax(mv, v), ma = dmax(ma, acc), mj = dmax(mj, j);
                }
                if (f) {
                    double ff = fabs(f[k]), pp = fabs(f[k] * qd[k]);
                    if (i == a)
                        mf = ff, mp = pp;
                    else
                        mf = dmax(mf, ff), mp = dmax(mp, pp);
                }
            }
            peak_v[4 * g + d] = mv;
            peak_a[4 * g + d] = ma;
            peak_j[4 * g + d] = mj;
            if (f) {
                peak_f[4 * g + d] = mf;
                peak_p[4 * g + d] = mp;
            }
        }
        if (!f)
            continue;
        /* row sums (0.0, then each drive in turn) of the clipped and of the net power, and their
           trapezoids between consecutive samples */
        for (int net = 0; net < 2; net++) {
            double before = 0.0;
            for (long i = a; i < b; i++) {
                double sum = 0.0;
                for (int d = 0; d < 4; d++) {
                    double p = f[4 * i + d] * qd[4 * i + d];
                    sum += net ? p : np_max0(p);
                }
                if (i > a)
                    trap[i - 1] = (t[i] - t[i - 1]) * (sum + before) / 2.0;
                before = sum;
            }
            (net ? work : energy)[g] = 0.0 + np_pairwise_sum(trap + a, b - 1 - a);
        }
    }
}

/* travel_group_checks without forces: the peaks of |qd|, |qdd| and the jerk only. */
void travel_group_peaks(long groups, const long *edges, const double *t, const double *qd, const double *qdd,
                        double *peak_v, double *peak_a, double *peak_j)
{
    travel_group_checks(groups, edges, t, 0, qd, qdd, 0, 0, peak_v, peak_a, peak_j, 0, 0, 0);
}

/* StackedLaws.state: (s, sd, sdd) of law g[r] at time t[r] for every r, into out (3, m): rows of
   laws (41 doubles each: t0[8], p[8], v[8], a[8], j[7], duration, length).  Returns -1 where some
   g is out of range (numpy's take raises there), else 0. */
long travel_law_state(long m, long n_laws, const long *g, const double *t, const double *laws, double *out)
{
    double *s = out, *sd = out + m, *sdd = out + 2 * m;
    for (long r = 0; r < m; r++)
        if (g[r] < 0 || g[r] >= n_laws)
            return -1;
    for (long r = 0; r < m; r++) {
        const double *row = laws + 41 * g[r];
        const double *st = row, *pp = row + 8, *pv = row + 16, *pa = row + 24, *pj = row + 32;
        double tt = np_clip(t[r], 0.0, row[39]);
        long k = -1;
        for (int col = 0; col < 8; col++)
            k += st[col] <= tt;
        k = k < 0 ? 0 : (k > 6 ? 6 : k);
        double d = tt - st[k];
        double a = pa[k], v = pv[k], p = pp[k], j = pj[k];
        double ss = p + d * (v + d * (a / 2 + d * j / 6));
        s[r] = np_clip(ss, 0.0, row[40]);
        sd[r] = v + d * (a + d * j / 2);
        sdd[r] = a + d * j;
    }
    return 0;
}

/* _ScaledProfiles' terms of m values: the rigid forces' step moving - rest, and |N|^2's
   coefficients in lam^2 through the three evaluations (a = y0, b = (y1 - y0) - c,
   c = 2 (y1 - 2 yh + y0), each y the normal squared): numpy's operations in numpy's order. */
void travel_coefficients(long m, const double *rest_f, const double *moving_f, const double *rest_n,
                         const double *half_n, const double *moving_n, double *step, double *a, double *b,
                         double *c)
{
    for (long k = 0; k < m; k++) {
        step[k] = moving_f[k] - rest_f[k];
        double y0 = rest_n[k] * rest_n[k], yh = half_n[k] * half_n[k], y1 = moving_n[k] * moving_n[k];
        double curvature = 2 * ((y1 - 2 * yh) + y0);
        a[k] = y0;
        b[k] = (y1 - y0) - curvature;
        c[k] = curvature;
    }
}
