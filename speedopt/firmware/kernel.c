/* Compiled loops of speedopt.firmware (speedopt): the acceleration caps of written lines and Klipper's
   look-ahead flush.

   line_caps: the largest acceleration along straight lines that keeps every drive within its limits.

   The loop form of speedopt.firmware.encode._LineLoads.largest (numpy), which stays the reference
   and the fallback: the same formulas, evaluated per point, drive and speed instead of as whole
   arrays.  Build without -ffast-math and with -ffp-contract=off.

   Per point i and drive j, table[i][q][j] (m x 11 x 4, C order) holds for q = 0 .. 10 the path
   coefficients a, b, c, k, k2 and the dot products aa, ab, ac, bb, bc, cc of the drive's
   normal-reaction vectors N = N1 x + nb sd^2 + nc (N1 = na).  Along the line at path speed sd and acceleration x:
     f = a x + beta + mu tanh(k sd / scale) |N|,   beta = b sd^2 + c + coulomb tanh(.) + viscous k sd,
     drive acceleration k x + k2 sd^2.
   Speeds checked: low, high, where b sd^2 + viscous k sd peaks (clipped into [low, high]), and at
   rest (low == 0) also just off it (friction full, in the direction of motion).
   |f| <= L, L = force or power / |k sd| (the lower; none: inf), has its boundary at the roots of
   (a x + beta -+ L)^2 = mu'^2 |N|^2; a root is kept where |f| is at the bound (1e-6 relative).
*/

/* -O3 (over KERNEL_FLAGS' -O2): some 15 % off line_caps_two; the same IEEE operations (no fast-math,
   no contraction). */
#pragma GCC optimize("O3", "fp-contract=off")

#include <math.h>
#include <stdlib.h>
#include <string.h>

/* The friction's sign, tanh(u), without the call where |u| >= 22: libm's tanh is +-1 there (the
   C library's tanh returns +-1 from 22 on; checked at the first call, at points from 22 up to
   infinity, as a monotone tanh would be everywhere there: a libm that is not keeps the call).
   Some three calls in four on the fixtures are there (u = k sd / scale, scale 1 mm/s). */
#define TANH_FLAT_FROM 22.0
static int tanh_flat = -1; /* -1: not checked yet */

static int tanh_flat_check(void)
{
    volatile double from = TANH_FLAT_FROM; /* (volatile: checked at run time, not folded by the compiler) */
    for (double x = from; x < 1e3; x = x * 1.0009765625 + 1e-3)
        if (tanh(x) != 1.0 || tanh(-x) != -1.0)
            return 0;
    volatile double far[] = {22.000000000000004, 1e3, 1e10, 1e300, 1.7976931348623157e308, INFINITY};
    for (int q = 0; q < 6; q++)
        if (tanh(far[q]) != 1.0 || tanh(-far[q]) != -1.0)
            return 0;
    return 1;
}

static inline double sign_tanh(double u)
{
    if (tanh_flat < 0)
        tanh_flat = tanh_flat_check();
    if (tanh_flat && fabs(u) >= TANH_FLAT_FROM)
        return u > 0 ? 1.0 : -1.0;
    return tanh(u);
}

/* Whether tanh is taken as +-1 from 22 on (the check's verdict; for the tests). */
int line_tanh_flat(void)
{
    if (tanh_flat < 0)
        tanh_flat = tanh_flat_check();
    return tanh_flat;
}

/* Whether a nonzero bound x would lower none of the `count` caps (up: speeding up, down: slowing
   down) of its sign: then it need not be tested. */
static inline int lowers_none(double x, const double *up, const double *down, int count)
{
    for (int q = 0; q < count; q++)
        if ((x > 0 && x < up[q]) || (x < 0 && -x < down[q]))
            return 0;
    return 1;
}

/* A bound x found at the limit: folded into each of the `count` caps of its sign. */
static inline void fold_bound(double x, double *up, double *down, int count)
{
    for (int q = 0; q < count; q++) {
        if (x > 0 && x < up[q])
            up[q] = x;
        if (x < 0 && -x < down[q])
            down[q] = -x;
    }
}

static inline void bound_roots(double a, double beta, double mc, double aa, double q1, double q0, double bound,
                               double *up, double *down, int count)
{
    double mm = mc * mc, quad = a * a - mm * aa;
    for (int side = 0; side < 2; side++) {
        double shift = beta - (side == 0 ? 1.0 : -1.0) * bound;
        double half_b = a * shift - mm * q1;
        double cst = shift * shift - mm * q0;
        double disc = half_b * half_b - quad * cst;
        double root = sqrt(disc > 0.0 ? disc : 0.0);
        double qq = -(half_b + (half_b >= 0 ? root : -root));
        double xs[2] = {qq / quad, cst / qq};
        for (int r = 0; r < 2; r++) {
            double x = xs[r];
            if (!isfinite(x) || x == 0.0)
                continue;
            if (lowers_none(x, up, down, count))
                continue; /* it would not lower a cap of its sign: no need to test it */
            double n2 = (aa * x + 2.0 * q1) * x + q0;
            double f = a * x + beta + mc * sqrt(n2 > 0.0 ? n2 : 0.0);
            if (fabs(f) >= bound * (1.0 - 1e-6))
                fold_bound(x, up, down, count);
        }
    }
}

/* The limits and friction of line_caps, in one place. */
struct cap_limits {
    double force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel;
};

/* One speed sd of drive e of a point (t: its 44 table values): what the limits allow of the
   acceleration along the line, folded into up and down (the caps for speeding up and slowing
   down; `count` pairs of them, each the lowest of its own bounds: a speed that two speed ranges
   check is evaluated once for both), and *brk set where cruising at sd already breaks a limit;
   off_rest: just off rest (friction full in the direction of motion where sd is 0). */
static inline void speed_caps_n(const double *t, int e, double sd, int off_rest, const struct cap_limits *lim,
                                double *up, double *down, int count, int *brk)
{
    const double *a = t, *b = t + 4, *c = t + 8, *k = t + 12, *k2 = t + 16, *aa = t + 20, *ab = t + 24,
                 *ac = t + 28, *bb = t + 32, *bc = t + 36, *cc = t + 40;
    double qd = k[e] * sd, sd2 = sd * sd, sgn;
    if (off_rest && !(sd > 0)) {
        sgn = k[e] > 0 ? 1.0 : (k[e] < 0 ? -1.0 : 0.0);
    } else { /* (tanh(+-0) is +-0, C99 F.9.2.6: at rest no call is made) */
        double u = qd / lim->scale;
        sgn = u == 0.0 ? u : sign_tanh(u);
    }
    double bound = lim->force >= 0 ? lim->force : INFINITY;
    if (lim->power >= 0 && qd != 0) {
        double p = lim->power / fabs(qd);
        if (p < bound)
            bound = p;
    }
    if (isfinite(bound)) {
        double beta = b[e] * sd2 + c[e] + lim->coulomb * sgn + lim->viscous * qd;
        double mc = lim->mu * sgn;
        double q1 = ab[e] * sd2 + ac[e];
        double q0 = (bb[e] * sd2 + 2.0 * bc[e]) * sd2 + cc[e];
        if (fabs(beta + mc * sqrt(q0)) > bound)
            *brk = 1;
        bound_roots(a[e], beta, mc, aa[e], q1, q0, bound, up, down, count);
    }
    if (lim->accel >= 0) {
        double k2sd2 = k2[e] * sd2;
        if (fabs(k2sd2) > lim->accel)
            *brk = 1;
        if (k[e] != 0) {
            double hi = (lim->accel - k2sd2) / k[e], lo = (-lim->accel - k2sd2) / k[e];
            double top = k[e] > 0 ? hi : lo, bottom = k[e] > 0 ? lo : hi;
            for (int q = 0; q < count; q++) {
                if (top < up[q])
                    up[q] = top;
                if (-bottom < down[q])
                    down[q] = -bottom;
            }
        }
    }
}

static inline void speed_caps(const double *t, int e, double sd, int off_rest, const struct cap_limits *lim,
                              double *up, double *down, int *brk)
{
    speed_caps_n(t, e, sd, off_rest, lim, up, down, 1, brk);
}

/* Where drive e's speed terms b sd^2 + viscous k sd peak (0 where b is 0). */
static inline double speed_turn(const double *t, int e, double viscous)
{
    double b = t[4 + e], k = t[12 + e];
    return b != 0 ? -viscous * k / (2.0 * b) : 0.0;
}

/* The speeds low and high, the drives' turns between them, and at rest (low == 0) just off it:
   their caps folded into up and down (the high speed left out with skip_high). */
static inline void range_caps(const double *t, double low, double high, int skip_high, const struct cap_limits *lim,
                              double *up, double *down, int *brk)
{
    if (!skip_high) /* (first: it binds most often, and the bounds it sets prune the roots after it) */
        for (int e = 0; e < 4; e++)
            speed_caps(t, e, high, 0, lim, up, down, brk);
    for (int e = 0; e < 4; e++) {
        double turn = speed_turn(t, e, lim->viscous);
        double inner = turn < low ? low : (turn > high ? high : turn);
        speed_caps(t, e, low, 0, lim, up, down, brk);
        if (!(inner == low || inner == high)) /* else the same speed again: the same terms */
            speed_caps(t, e, inner, 0, lim, up, down, brk);
        if (low == 0.0)
            speed_caps(t, e, low, 1, lim, up, down, brk);
    }
}

/* range_caps (without the high speed) from rest to high into the caps ups[0], downs[0] and from low
   to high into ups[1], downs[1], each speed that both check evaluated once for both: the same caps
   (each is the lowest of its own bounds, whatever else is folded beside it). */
static inline void two_range_caps(const double *t, double low, double high, const struct cap_limits *lim,
                                  double *ups, double *downs, int *brk)
{
    int same = low == 0.0 && !signbit(low); /* (the same speeds, bit for bit) */
    for (int e = 0; e < 4; e++) {
        double turn = speed_turn(t, e, lim->viscous);
        double inner_r = turn < 0.0 ? 0.0 : (turn > high ? high : turn);
        int in_r = !(inner_r == 0.0 || inner_r == high);
        if (same) {
            speed_caps_n(t, e, 0.0, 0, lim, ups, downs, 2, brk);
            if (in_r)
                speed_caps_n(t, e, inner_r, 0, lim, ups, downs, 2, brk);
            speed_caps_n(t, e, 0.0, 1, lim, ups, downs, 2, brk);
            continue;
        }
        double inner = turn < low ? low : (turn > high ? high : turn);
        int in = !(inner == low || inner == high);
        speed_caps(t, e, 0.0, 0, lim, ups, downs, brk);
        speed_caps(t, e, low, 0, lim, ups + 1, downs + 1, brk);
        if (in_r && in && inner_r == inner) {
            speed_caps_n(t, e, inner, 0, lim, ups, downs, 2, brk);
        } else {
            if (in_r)
                speed_caps(t, e, inner_r, 0, lim, ups, downs, brk);
            if (in)
                speed_caps(t, e, inner, 0, lim, ups + 1, downs + 1, brk);
        }
        speed_caps(t, e, 0.0, 1, lim, ups, downs, brk);
        if (low == 0.0)
            speed_caps(t, e, low, 1, lim, ups + 1, downs + 1, brk);
    }
}

/* The cap of the signs that matter from up and down, within [min_accel, max_accel]. */
static inline double signed_cap(double up, double down, double sign, const struct cap_limits *lim)
{
    double out = INFINITY;
    if (sign >= 0 && up < out)
        out = up;
    if (sign <= 0 && down < out)
        out = down;
    return out < lim->min_accel ? lim->min_accel : (out > lim->max_accel ? lim->max_accel : out);
}

/* cap[i]: the largest acceleration of the signs that matter (sign[i] >= 0: speeding up,
   <= 0: slowing down), within [min_accel, max_accel]; broken[i] = 1 where cruising at one of the
   speeds already breaks a limit (the caller searches those by bisection).  force, power, accel:
   the limits, < 0 for none.  (Each cap is the lowest of the bounds found, whatever the order
   the speeds and drives are taken in.) */
void line_caps(long m, const double *table, const double *low, const double *high, const double *sign,
               double force, double power, double accel, double coulomb, double mu, double viscous,
               double scale, double min_accel, double max_accel, double *cap, unsigned char *broken)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    for (long i = 0; i < m; i++) {
        double up = max_accel, down = max_accel;
        int brk = 0;
        range_caps(table + 44 * i, low[i], high[i], 0, &lim, &up, &down, &brk);
        cap[i] = signed_cap(up, down, sign[i], &lim);
        broken[i] = (unsigned char)brk;
    }
}

/* The lowest of the caps in cap_line over the lines that have a length (min_accel where none
   has): what a line without one gets (speedopt.firmware.encode._LineLoads.caps). */
static void fill_lengthless(long n, const double *length, double min_accel, double *cap_line)
{
    double lowest = INFINITY;
    int any = 0;
    for (long l = 0; l < n; l++)
        if (length[l] > 0) {
            any = 1;
            if (cap_line[l] < lowest)
                lowest = cap_line[l];
        }
    for (long l = 0; l < n; l++)
        if (!(length[l] > 0))
            cap_line[l] = any ? lowest : min_accel;
}

/* speedopt.firmware.encode._LineLoads.caps for two speed ranges at once, on the m points of n
   lines (point i belongs to line line[i]; low, high and sign per line): from rest to high with
   either sign (cap_rest), and from low to high with sign (cap_range), each the lowest over the
   line's points.  The high speed's terms are the same in both and made once.  Returns the number
   of points where cruising breaks a limit in either (then the caller's reference code is used). */
static long line_caps_two_scalar(long n, long m, const long *line, const double *table, const double *low,
                                 const double *high, const double *sign, const double *length, double force,
                                 double power, double accel, double coulomb, double mu, double viscous, double scale,
                                 double min_accel, double max_accel, double *cap_rest, double *cap_range)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    long broken = 0;
    for (long l = 0; l < n; l++)
        cap_rest[l] = cap_range[l] = INFINITY;
    for (long i = 0; i < m; i++) {
        const double *t = table + 44 * i;
        long l = line[i];
        double up_h = max_accel, down_h = max_accel;
        int brk = 0;
        for (int e = 0; e < 4; e++)
            speed_caps(t, e, high[l], 0, &lim, &up_h, &down_h, &brk);
        /* Both ranges start from the high speed's bounds (each cap is the lowest bound; starting
           lower only prunes roots above it); a sign that does not matter for the range starts at
           -inf, which no bound lowers and which prunes the roots of that sign. */
        double ups[2] = {up_h, sign[l] >= 0 ? up_h : -INFINITY}, downs[2] = {down_h, sign[l] <= 0 ? down_h : -INFINITY};
        two_range_caps(t, low[l], high[l], &lim, ups, downs, &brk);
        double up_r = ups[0], down_r = downs[0], up = ups[1], down = downs[1];
        double rest = signed_cap(up_r < up_h ? up_r : up_h, down_r < down_h ? down_r : down_h, 0.0, &lim);
        double range = signed_cap(up < up_h ? up : up_h, down < down_h ? down : down_h, sign[l], &lim);
        if (rest < cap_rest[l])
            cap_rest[l] = rest;
        if (range < cap_range[l])
            cap_range[l] = range;
        broken += brk;
    }
    fill_lengthless(n, length, min_accel, cap_rest);
    fill_lengthless(n, length, min_accel, cap_range);
    return broken;
}

/* line_caps_two with the four drives as the lanes of AVX2 vectors, where the processor has them
   (line_caps_vectors, chosen at the first call): each lane does speed_caps_n's operations for its
   drive in their order, rounding as they do (IEEE sqrt and division, no fused multiply-adds; tanh
   stays libm's, lane by lane), with the comparisons' NaN rules as blends.  Every speed the scalar
   code checks for a drive is checked in its lane (a speed checked twice adds the same bounds
   again), and every root is tested (the scalar code only skips roots that would lower no cap).
   The bounds are folded in another order than the scalar code's: each cap is the lowest of its
   bounds whatever the order, except that of a +0 and a -0 the first is kept; both are below
   min_accel and come out as min_accel, so the vectors are used only where min_accel > 0.  The
   scalar code is the reference: the tests compare the two bit for bit. */
#if defined(__x86_64__) || defined(__i386__)
#define CAPS_VECTORS 1
#include <immintrin.h>
#define CAPS_FN static inline __attribute__((target("avx2"), always_inline))

CAPS_FN __m256d caps_abs(__m256d x)
{
    return _mm256_and_pd(x, _mm256_castsi256_pd(_mm256_set1_epi64x(0x7fffffffffffffffLL)));
}

/* acc lowered to x in the lanes of keep where x < acc (the scalar fold's strict comparison) */
CAPS_FN __m256d caps_lower(__m256d acc, __m256d x, __m256d keep)
{
    return _mm256_blendv_pd(acc, x, _mm256_and_pd(keep, _mm256_cmp_pd(x, acc, _CMP_LT_OQ)));
}

/* speed_caps_n for the four drives at the speeds sd (lanes outside `active` add nothing): the
   lowest accepted bound of each sign into *up and *down, and the lanes where cruising breaks a
   limit into *brk. */
CAPS_FN void speed_caps_vec(const double *t, __m256d sd, int off_rest, __m256d active,
                            const struct cap_limits *lim, __m256d *up, __m256d *down, __m256d *brk)
{
    const __m256d zero = _mm256_setzero_pd(), inf = _mm256_set1_pd(INFINITY);
    __m256d a = _mm256_loadu_pd(t), b = _mm256_loadu_pd(t + 4), c = _mm256_loadu_pd(t + 8),
            k = _mm256_loadu_pd(t + 12), k2 = _mm256_loadu_pd(t + 16), aa = _mm256_loadu_pd(t + 20),
            ab = _mm256_loadu_pd(t + 24), ac = _mm256_loadu_pd(t + 28), bb = _mm256_loadu_pd(t + 32),
            bc = _mm256_loadu_pd(t + 36), cc = _mm256_loadu_pd(t + 40);
    __m256d qd = _mm256_mul_pd(k, sd), sd2 = _mm256_mul_pd(sd, sd);
    double sdl[4], kl[4], qdl[4], sgl[4];
    _mm256_storeu_pd(sdl, sd);
    _mm256_storeu_pd(kl, k);
    _mm256_storeu_pd(qdl, qd);
    for (int e = 0; e < 4; e++) {
        if (off_rest && !(sdl[e] > 0)) {
            sgl[e] = kl[e] > 0 ? 1.0 : (kl[e] < 0 ? -1.0 : 0.0);
        } else {
            double u = qdl[e] / lim->scale;
            sgl[e] = u == 0.0 ? u : sign_tanh(u);
        }
    }
    __m256d sgn = _mm256_loadu_pd(sgl);
    __m256d bound = _mm256_set1_pd(lim->force >= 0 ? lim->force : INFINITY);
    if (lim->power >= 0) {
        __m256d p = _mm256_div_pd(_mm256_set1_pd(lim->power), caps_abs(qd));
        __m256d take = _mm256_and_pd(_mm256_cmp_pd(qd, zero, _CMP_NEQ_UQ), _mm256_cmp_pd(p, bound, _CMP_LT_OQ));
        bound = _mm256_blendv_pd(bound, p, take);
    }
    /* (the acceleration's bounds first: they bind most often and prune the roots after them) */
    if (lim->accel >= 0) {
        __m256d acc = _mm256_set1_pd(lim->accel), k2sd2 = _mm256_mul_pd(k2, sd2);
        *brk = _mm256_or_pd(*brk, _mm256_and_pd(active, _mm256_cmp_pd(caps_abs(k2sd2), acc, _CMP_GT_OQ)));
        __m256d moving = _mm256_and_pd(active, _mm256_cmp_pd(k, zero, _CMP_NEQ_UQ));
        __m256d hi = _mm256_div_pd(_mm256_sub_pd(acc, k2sd2), k);
        __m256d lo = _mm256_div_pd(_mm256_sub_pd(_mm256_set1_pd(-lim->accel), k2sd2), k);
        __m256d positive = _mm256_cmp_pd(k, zero, _CMP_GT_OQ);
        __m256d top = _mm256_blendv_pd(lo, hi, positive), bottom = _mm256_blendv_pd(hi, lo, positive);
        *up = caps_lower(*up, top, moving);
        /* -bottom: the sign flipped, as C's unary minus */
        *down = caps_lower(*down, _mm256_xor_pd(bottom, _mm256_set1_pd(-0.0)), moving);
    }
    __m256d finite = _mm256_and_pd(active, _mm256_cmp_pd(caps_abs(bound), inf, _CMP_LT_OQ));
    if (_mm256_movemask_pd(finite)) {
        __m256d beta = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(b, sd2), c),
                                                   _mm256_mul_pd(_mm256_set1_pd(lim->coulomb), sgn)),
                                     _mm256_mul_pd(_mm256_set1_pd(lim->viscous), qd));
        __m256d mc = _mm256_mul_pd(_mm256_set1_pd(lim->mu), sgn);
        __m256d q1 = _mm256_add_pd(_mm256_mul_pd(ab, sd2), ac);
        __m256d q0 = _mm256_add_pd(
            _mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(bb, sd2), _mm256_mul_pd(_mm256_set1_pd(2.0), bc)), sd2), cc);
        __m256d cruise = caps_abs(_mm256_add_pd(beta, _mm256_mul_pd(mc, _mm256_sqrt_pd(q0))));
        *brk = _mm256_or_pd(*brk, _mm256_and_pd(finite, _mm256_cmp_pd(cruise, bound, _CMP_GT_OQ)));
        __m256d mm = _mm256_mul_pd(mc, mc), quad = _mm256_sub_pd(_mm256_mul_pd(a, a), _mm256_mul_pd(mm, aa));
        __m256d at_bound = _mm256_mul_pd(bound, _mm256_set1_pd(1.0 - 1e-6));
        for (int side = 0; side < 2; side++) {
            __m256d shift = _mm256_sub_pd(beta, _mm256_mul_pd(_mm256_set1_pd(side == 0 ? 1.0 : -1.0), bound));
            __m256d half_b = _mm256_sub_pd(_mm256_mul_pd(a, shift), _mm256_mul_pd(mm, q1));
            __m256d cst = _mm256_sub_pd(_mm256_mul_pd(shift, shift), _mm256_mul_pd(mm, q0));
            __m256d disc = _mm256_sub_pd(_mm256_mul_pd(half_b, half_b), _mm256_mul_pd(quad, cst));
            __m256d root = _mm256_sqrt_pd(_mm256_blendv_pd(zero, disc, _mm256_cmp_pd(disc, zero, _CMP_GT_OQ)));
            __m256d signed_root = _mm256_blendv_pd(_mm256_xor_pd(root, _mm256_set1_pd(-0.0)), root,
                                                   _mm256_cmp_pd(half_b, zero, _CMP_GE_OQ));
            /* -(p): the sign flipped, as C's unary minus */
            __m256d qq = _mm256_xor_pd(_mm256_add_pd(half_b, signed_root), _mm256_set1_pd(-0.0));
            __m256d xs[2] = {_mm256_div_pd(qq, quad), _mm256_div_pd(cst, qq)};
            for (int r = 0; r < 2; r++) {
                __m256d x = xs[r];
                __m256d ok = _mm256_and_pd(_mm256_and_pd(finite, _mm256_cmp_pd(caps_abs(x), inf, _CMP_LT_OQ)),
                                           _mm256_cmp_pd(x, zero, _CMP_NEQ_UQ));
                /* a root that would lower no cap of its sign need not be tested */
                __m256d lowers = _mm256_or_pd(
                    _mm256_and_pd(_mm256_cmp_pd(x, zero, _CMP_GT_OQ), _mm256_cmp_pd(x, *up, _CMP_LT_OQ)),
                    _mm256_and_pd(_mm256_cmp_pd(x, zero, _CMP_LT_OQ),
                                  _mm256_cmp_pd(_mm256_xor_pd(x, _mm256_set1_pd(-0.0)), *down, _CMP_LT_OQ)));
                ok = _mm256_and_pd(ok, lowers);
                if (!_mm256_movemask_pd(ok))
                    continue;
                __m256d n2 = _mm256_add_pd(
                    _mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(aa, x), _mm256_mul_pd(_mm256_set1_pd(2.0), q1)), x), q0);
                __m256d f = _mm256_add_pd(
                    _mm256_add_pd(_mm256_mul_pd(a, x), beta),
                    _mm256_mul_pd(mc, _mm256_sqrt_pd(_mm256_blendv_pd(zero, n2, _mm256_cmp_pd(n2, zero, _CMP_GT_OQ)))));
                ok = _mm256_and_pd(ok, _mm256_cmp_pd(caps_abs(f), at_bound, _CMP_GE_OQ));
                *up = caps_lower(*up, x, _mm256_and_pd(ok, _mm256_cmp_pd(x, zero, _CMP_GT_OQ)));
                *down = caps_lower(*down, _mm256_xor_pd(x, _mm256_set1_pd(-0.0)),
                                    _mm256_and_pd(ok, _mm256_cmp_pd(x, zero, _CMP_LT_OQ)));
            }
        }
    }
}

CAPS_FN double caps_lowest(__m256d v)
{
    double l[4];
    _mm256_storeu_pd(l, v);
    double out = l[0];
    for (int e = 1; e < 4; e++)
        if (l[e] < out)
            out = l[e];
    return out;
}

/* The drives' turning speeds (speed_turn) of a point's table row t, four lanes. */
CAPS_FN __m256d drive_turns(const double *t, double viscous)
{
    const __m256d zero = _mm256_setzero_pd();
    __m256d b = _mm256_loadu_pd(t + 4), k = _mm256_loadu_pd(t + 12);
    return _mm256_blendv_pd(
        zero, _mm256_div_pd(_mm256_mul_pd(_mm256_set1_pd(-viscous), k), _mm256_mul_pd(_mm256_set1_pd(2.0), b)),
        _mm256_cmp_pd(b, zero, _CMP_NEQ_UQ));
}

/* The turns clipped to [low, high], and in *inside the lanes strictly between them (the inner
   speeds of a range, as the scalar code takes them). */
CAPS_FN __m256d inner_speeds(__m256d turn, __m256d low, __m256d high, __m256d *inside)
{
    __m256d inner = _mm256_blendv_pd(_mm256_blendv_pd(turn, high, _mm256_cmp_pd(turn, high, _CMP_GT_OQ)), low,
                                     _mm256_cmp_pd(turn, low, _CMP_LT_OQ));
    *inside = _mm256_andnot_pd(_mm256_or_pd(_mm256_cmp_pd(inner, low, _CMP_EQ_OQ),
                                            _mm256_cmp_pd(inner, high, _CMP_EQ_OQ)),
                               _mm256_castsi256_pd(_mm256_set1_epi64x(-1)));
    return inner;
}

__attribute__((target("avx2"))) static long line_caps_two_vector(
    long n, long m, const long *line, const double *table, const double *low, const double *high, const double *sign,
    const double *length, double force, double power, double accel, double coulomb, double mu, double viscous,
    double scale, double min_accel, double max_accel, double *cap_rest, double *cap_range)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    const __m256d zero = _mm256_setzero_pd(), all = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    const __m256d vmax = _mm256_set1_pd(max_accel);
    long broken = 0;
    for (long l = 0; l < n; l++)
        cap_rest[l] = cap_range[l] = INFINITY;
    for (long i = 0; i < m; i++) {
        const double *t = table + 44 * i;
        long l = line[i];
        double lw = low[l], hg = high[l];
        __m256d brk = zero;
        __m256d up_h = vmax, down_h = vmax;
        __m256d vhigh = _mm256_set1_pd(hg), vlow = _mm256_set1_pd(lw);
        speed_caps_vec(t, vhigh, 0, all, &lim, &up_h, &down_h, &brk);
        /* the drives' turns (speed_turn) and the inner speeds of both ranges */
        __m256d turn = drive_turns(t, viscous), in_r;
        __m256d inner_r = inner_speeds(turn, zero, vhigh, &in_r);
        /* caps of the range from rest (0) and from low (1), from the high speed's lowest bounds (a
           sign that does not matter for the range from -inf: see line_caps_two_scalar) */
        double uh = caps_lowest(up_h), dh = caps_lowest(down_h);
        __m256d up0 = _mm256_set1_pd(uh), down0 = _mm256_set1_pd(dh);
        __m256d up1 = _mm256_set1_pd(sign[l] >= 0 ? uh : -INFINITY), down1 = _mm256_set1_pd(sign[l] <= 0 ? dh : -INFINITY);
        speed_caps_vec(t, zero, 0, all, &lim, &up0, &down0, &brk);
        speed_caps_vec(t, zero, 1, all, &lim, &up0, &down0, &brk);
        speed_caps_vec(t, inner_r, 0, in_r, &lim, &up0, &down0, &brk);
        if (lw == 0.0 && !signbit(lw)) { /* the same speeds, bit for bit */
            up1 = sign[l] >= 0 ? up0 : up1;
            down1 = sign[l] <= 0 ? down0 : down1;
        } else {
            __m256d in, inner = inner_speeds(turn, vlow, vhigh, &in);
            speed_caps_vec(t, vlow, 0, all, &lim, &up1, &down1, &brk);
            speed_caps_vec(t, inner, 0, in, &lim, &up1, &down1, &brk);
            if (lw == 0.0)
                speed_caps_vec(t, vlow, 1, all, &lim, &up1, &down1, &brk);
        }
        double up_r = caps_lowest(up0), down_r = caps_lowest(down0), up = caps_lowest(up1), down = caps_lowest(down1);
        double rest = signed_cap(up_r < uh ? up_r : uh, down_r < dh ? down_r : dh, 0.0, &lim);
        double range = signed_cap(up < uh ? up : uh, down < dh ? down : dh, sign[l], &lim);
        if (rest < cap_rest[l])
            cap_rest[l] = rest;
        if (range < cap_range[l])
            cap_range[l] = range;
        broken += _mm256_movemask_pd(brk) != 0;
    }
    fill_lengthless(n, length, min_accel, cap_rest);
    fill_lengthless(n, length, min_accel, cap_range);
    return broken;
}
#else
#define CAPS_VECTORS 0
#endif

static int caps_level = -1; /* -1: not chosen yet; 0: scalar; 1: AVX2 vectors */

/* line_caps_two's code: want < 0 the default (the AVX2 vectors where the processor has them), 0
   the scalar code, 1 the vectors where the processor has them.  Returns the one in effect. */
int line_caps_vectors(int want)
{
    caps_level = vector_choice(want, CAPS_VECTORS);
    return caps_level;
}

long line_caps_two(long n, long m, const long *line, const double *table, const double *low, const double *high,
                   const double *sign, const double *length, double force, double power, double accel,
                   double coulomb, double mu, double viscous, double scale, double min_accel, double max_accel,
                   double *cap_rest, double *cap_range)
{
    if (caps_level < 0)
        line_caps_vectors(-1);
#if CAPS_VECTORS
    if (caps_level > 0 && min_accel > 0)
        return line_caps_two_vector(n, m, line, table, low, high, sign, length, force, power, accel, coulomb, mu,
                                    viscous, scale, min_accel, max_accel, cap_rest, cap_range);
#endif
    return line_caps_two_scalar(n, m, line, table, low, high, sign, length, force, power, accel, coulomb, mu,
                                viscous, scale, min_accel, max_accel, cap_rest, cap_range);
}

/* speedopt.firmware.encode._LineLoads.holds on p points of n lines: point k is row point[k] of
   the table and belongs to line line[k] (low, high, sign and the acceleration x per line).
   good[l] = 1 where x[l] is within the cap at every point of line l, or the line has no length.
   Returns the number of points where the cap alone does not decide (cruising breaks a limit, the
   cap is at min_accel, or x is above max_accel): then the caller's reference code is used. */
static long line_holds_scalar(long n, long p, const long *point, const long *line, const double *table,
                              const double *low, const double *high, const double *sign, const double *x,
                              const double *length, double force, double power, double accel, double coulomb,
                              double mu, double viscous, double scale, double min_accel, double max_accel,
                              unsigned char *good)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    long odd = 0;
    for (long l = 0; l < n; l++)
        good[l] = 1;
    for (long k = 0; k < p; k++) {
        long l = line[k];
        /* Only whether the cap reaches x matters (and whether it is at min_accel): the bounds start
           at x (where x is inside (min_accel, max_accel]) instead of max_accel, which prunes the
           roots above it; a cap found at x holds, as the full one would (it is x or above), and
           one below x is the full cap.  A sign that does not matter starts at -inf. */
        double from = x[l] > min_accel && x[l] <= max_accel ? x[l] : max_accel;
        double up = sign[l] >= 0 ? from : -INFINITY, down = sign[l] <= 0 ? from : -INFINITY;
        int brk = 0;
        range_caps(table + 44 * point[k], low[l], high[l], 0, &lim, &up, &down, &brk);
        double cap = signed_cap(up, down, sign[l], &lim);
        if (brk || cap <= min_accel || x[l] > max_accel)
            odd++;
        if (!(x[l] <= cap))
            good[l] = 0;
    }
    for (long l = 0; l < n; l++)
        if (length[l] == 0)
            good[l] = 1;
    return odd;
}

/* line_holds with the four drives as AVX2 lanes (line_caps_vectors), as line_caps_two_vector:
   each lane the scalar code's operations, the bounds folded in another order (the same caps
   where min_accel > 0). */
#if CAPS_VECTORS
__attribute__((target("avx2"))) static long line_holds_vector(
    long n, long p, const long *point, const long *line, const double *table, const double *low, const double *high,
    const double *sign, const double *x, const double *length, double force, double power, double accel,
    double coulomb, double mu, double viscous, double scale, double min_accel, double max_accel, unsigned char *good)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    const __m256d zero = _mm256_setzero_pd(), all = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    long odd = 0;
    for (long l = 0; l < n; l++)
        good[l] = 1;
    for (long q = 0; q < p; q++) {
        long l = line[q];
        const double *t = table + 44 * point[q];
        double lw = low[l], hg = high[l];
        double from = x[l] > min_accel && x[l] <= max_accel ? x[l] : max_accel;
        __m256d up = _mm256_set1_pd(sign[l] >= 0 ? from : -INFINITY);
        __m256d down = _mm256_set1_pd(sign[l] <= 0 ? from : -INFINITY);
        __m256d brk = zero, vhigh = _mm256_set1_pd(hg), vlow = _mm256_set1_pd(lw);
        speed_caps_vec(t, vhigh, 0, all, &lim, &up, &down, &brk);
        __m256d in, inner = inner_speeds(drive_turns(t, viscous), vlow, vhigh, &in);
        speed_caps_vec(t, vlow, 0, all, &lim, &up, &down, &brk);
        speed_caps_vec(t, inner, 0, in, &lim, &up, &down, &brk);
        if (lw == 0.0)
            speed_caps_vec(t, vlow, 1, all, &lim, &up, &down, &brk);
        double cap = signed_cap(caps_lowest(up), caps_lowest(down), sign[l], &lim);
        if (_mm256_movemask_pd(brk) || cap <= min_accel || x[l] > max_accel)
            odd++;
        if (!(x[l] <= cap))
            good[l] = 0;
    }
    for (long l = 0; l < n; l++)
        if (length[l] == 0)
            good[l] = 1;
    return odd;
}
#endif

long line_holds(long n, long p, const long *point, const long *line, const double *table, const double *low,
                const double *high, const double *sign, const double *x, const double *length, double force,
                double power, double accel, double coulomb, double mu, double viscous, double scale,
                double min_accel, double max_accel, unsigned char *good)
{
    if (caps_level < 0)
        line_caps_vectors(-1);
#if CAPS_VECTORS
    if (caps_level > 0 && min_accel > 0)
        return line_holds_vector(n, p, point, line, table, low, high, sign, x, length, force, power, accel, coulomb,
                                 mu, viscous, scale, min_accel, max_accel, good);
#endif
    return line_holds_scalar(n, p, point, line, table, low, high, sign, x, length, force, power, accel, coulomb, mu,
                             viscous, scale, min_accel, max_accel, good);
}

/* Klipper's current look-ahead flush of one stretch (rest after its last move): the loop form of
   speedopt.firmware.klipper._flush_current, the same operations in the same order (Python's
   min(p, q) is q only where q < p). */
#define PY_MIN(p, q) ((q) < (p) ? (q) : (p))

void flush_current(long n, const double *delta, const double *smooth, const double *max_start,
                   const double *max_smooth, const double *max_cruise, double *start2, double *cruise2,
                   double *end2, unsigned char *has_cruise)
{
    /* backward pass: start2 holds s_v2, end2 the next start, cruise2 the cruise where decided */
    double next_start = 0.0, next_smooth = 0.0, peak = 0.0;
    long pending = 0;
    for (long i = n - 1; i >= 0; i--) {
        double reachable = next_start + delta[i];
        double s_v2 = PY_MIN(max_start[i], reachable);
        pending += 1;
        double reach_smooth = next_smooth + smooth[i];
        double sm_v2 = PY_MIN(max_smooth[i], reach_smooth);
        has_cruise[i] = 0;
        if (sm_v2 < reach_smooth) {
            if (sm_v2 + smooth[i] > next_smooth || pending > 1)
                peak = (sm_v2 + reach_smooth) * 0.5;
            cruise2[i] = PY_MIN(PY_MIN((s_v2 + reachable) * 0.5, max_cruise[i]), peak);
            has_cruise[i] = 1;
            pending = 0;
        }
        start2[i] = s_v2;
        end2[i] = next_start;
        next_start = s_v2;
        next_smooth = sm_v2;
    }
    double prev_cruise = 0.0;
    for (long i = 0; i < n; i++) {
        double s_v2 = start2[i], c_v2 = has_cruise[i] ? cruise2[i] : PY_MIN(prev_cruise, s_v2);
        start2[i] = PY_MIN(s_v2, c_v2);
        cruise2[i] = c_v2;
        end2[i] = PY_MIN(end2[i], c_v2);
        prev_cruise = c_v2;
    }
}

/* calc_junction's forward recurrence of speedopt.firmware.klipper.plan: each move's largest start
   (max_start) and smoothed start (max_smooth), squared; 0 at the first move, after a forced stop
   and where the junction cap is NaN (a junction with an extrude-only move). */
void junction_forward(long n, const double *cap, const double *delta, const double *smooth,
                      const unsigned char *stop, double *max_start, double *max_smooth)
{
    for (long k = 0; k < n; k++) {
        max_start[k] = 0.0;
        max_smooth[k] = 0.0;
        if (stop[k] || k == 0 || cap[k] != cap[k])
            continue;
        double v2 = PY_MIN(cap[k], max_start[k - 1] + delta[k - 1]);
        max_start[k] = v2;
        max_smooth[k] = PY_MIN(v2, max_smooth[k - 1] + smooth[k - 1]);
    }
}

/* speedopt.firmware.encode.ChainEncoder._klipper_profile: Klipper's look-ahead over the rows
   base .. n-1 (the first starting at most at carry), at rest at the end if final, else free; with
   free_, a chain's start (restart) may begin at its top speed after a virtual row that can stop
   from any speed.  Squared start, cruise and end speeds into s2, c2, e2 (rows below base untouched).
   Returns 0, or -1 when out of memory. */

int klipper_profile(long n, const double *cap, const double *delta, const double *top, const unsigned char *restart,
                    long base, double carry, int final, int free_, double *s2, double *c2, double *e2)
{
    long size = 2 * n + 2, m = 0;
    double *work = malloc(sizeof(double) * 6 * size);
    long *row = malloc(sizeof(long) * size);
    unsigned char *hc = malloc(size);
    if (!work || !row || !hc) {
        free(work);
        free(row);
        free(hc);
        return -1;
    }
    double *ms = work, *dl = work + size, *tp = work + 2 * size, *ws = work + 3 * size, *wc = work + 4 * size,
           *we = work + 5 * size;
    for (long j = base; j < n; j++) {
        if (free_ && restart[j] && j > base)
            row[m++] = -1;
        row[m++] = j;
    }
    if (!final)
        row[m++] = -1;
    for (long i = 0; i < m; i++) {
        long j = row[i];
        if (j < 0) { /* stands for what is not planned: it can stop from any speed at once */
            ms[i] = PY_MIN(tp[i - 1], ms[i - 1] + dl[i - 1]);
            dl[i] = 1e30;
            tp[i] = 1e30;
            continue;
        }
        double v2;
        if (restart[j] || (i == 0 && !base))
            v2 = free_ ? top[j] : 0.0;
        else if (i == 0)
            v2 = PY_MIN(cap[j], carry);
        else
            v2 = PY_MIN(cap[j], ms[i - 1] + dl[i - 1]);
        ms[i] = v2;
        dl[i] = delta[j];
        tp[i] = top[j];
    }
    flush_current(m, dl, dl, ms, ms, tp, ws, wc, we, hc);
    for (long i = 0; i < m; i++) {
        if (row[i] >= 0) {
            s2[row[i]] = ws[i];
            c2[row[i]] = wc[i];
            e2[row[i]] = we[i];
        }
    }
    free(work);
    free(row);
    free(hc);
    return 0;
}

/* speedopt.firmware.encode.ChainEncoder._level_plan: the largest profile through the junction
   caps with the rows' speed changes delta, speed^2 at every row's start and at the end (f, n + 1
   values; f[0 .. base-1] left 0). */
void level_plan(long n, const double *cap, const double *delta, const double *top, const unsigned char *restart,
                long base, double carry, int final, double *f)
{
    for (long j = 0; j <= n; j++)
        f[j] = 0.0;
    f[base] = (base && !restart[base]) ? PY_MIN(cap[base], carry) : 0.0;
    for (long j = base + 1; j < n; j++)
        f[j] = restart[j] ? 0.0 : PY_MIN(cap[j], f[j - 1] + delta[j - 1]);
    f[n] = final ? 0.0 : PY_MIN(top[n - 1], f[n - 1] + delta[n - 1]);
    for (long j = n - 1; j >= base; j--)
        f[j] = PY_MIN(f[j], f[j + 1] + delta[j]);
}

/* numpy.minimum / numpy.maximum of two doubles: a NaN in either is the result (the first if both). */
#define NP_MIN(p, q) (((p) <= (q) || isnan(p)) ? (p) : (q))
#define NP_MAX(p, q) (((p) >= (q) || isnan(p)) ? (p) : (q))

/* Klipper's Move.__init__ with the extruder's check_move, and calc_junction's caps that do not
   depend on the look-ahead ("current" look-ahead), for rows written as the encoder writes them:
   the loop form of speedopt.firmware.klipper._move_setup and _junction_caps, the same operations
   in the same order.  Row i goes from (xyz0[i], e0[i]) to (xyz1[i], e1[i]) (mm; xyz n x 3) at
   F feed[i] (mm/min) and acceleration accel[i] (mm/s^2), its junction deviation jd_num / accel[i].
   Out: cap[i] the junction cap at row i's start ((mm/s)^2; no_cap where the planner's is NaN:
   at row 0 and where a row is extrude-only), delta_v2[i] = 2 d accel and max_cruise_v2[i]. */
void junction_table(long n, const double *xyz0, const double *e0, const double *xyz1, const double *e1,
                    const double *feed, const double *accel, double max_velocity, double jd_num,
                    double extrude_only_velocity, double extrude_only_accel, double instant_corner_velocity,
                    double min_move, double extrude_only_move_accel, double no_junction_limit,
                    double no_cap, double *cap, double *delta_v2, double *max_cruise_v2)
{
    double pr[4] = {0.0, 0.0, 0.0, 0.0}, p_acc = 0.0, p_jd = 0.0;
    int p_kin = 0;
    for (long i = 0; i < n; i++) {
        double ax[4] = {xyz1[3 * i] - xyz0[3 * i], xyz1[3 * i + 1] - xyz0[3 * i + 1],
                        xyz1[3 * i + 2] - xyz0[3 * i + 2], e1[i] - e0[i]};
        double move_d = sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]);
        int kin = move_d >= min_move;
        if (!kin) {
            ax[0] = ax[1] = ax[2] = 0.0;
            move_d = fabs(ax[3]);
        }
        double speed = feed[i] / 60.0;
        double acc = kin ? accel[i] : extrude_only_move_accel;
        double velocity = kin ? NP_MIN(speed, max_velocity) : speed;
        double inv = move_d > 0 ? 1.0 / move_d : 0.0;
        double r[4] = {ax[0] * inv, ax[1] * inv, ax[2] * inv, ax[3] * inv};
        double mc = velocity * velocity;
        int limited = (ax[3] != 0) && ((ax[0] == 0 && ax[1] == 0) || r[3] < 0);
        if (limited) {
            double inv_r = 1.0 / fabs(r[3]);
            double v_lim = extrude_only_velocity * inv_r, a_lim = extrude_only_accel * inv_r;
            if (v_lim * v_lim < mc)
                mc = v_lim * v_lim;
            acc = NP_MIN(acc, a_lim);
        }
        double delta = 2.0 * move_d * acc;
        double jd = jd_num / accel[i];
        cap[i] = no_cap;
        if (i > 0 && kin && p_kin) {
            double diff_r = r[3] - pr[3];
            double pmc = max_cruise_v2[i - 1];
            double ev = instant_corner_velocity / fabs(diff_r);
            double extruder_v2 = diff_r != 0 ? ev * ev : mc;
            double cos_t = -(r[0] * pr[0] + r[1] * pr[1] + r[2] * pr[2]);
            double base = NP_MIN(NP_MIN(mc, pmc), extruder_v2);
            base = NP_MIN(base, no_junction_limit);
            double sin_d2 = sqrt(NP_MAX(0.5 * (1.0 - cos_t), 0.0));
            double cos_d2 = sqrt(NP_MAX(0.5 * (1.0 + cos_t), 0.0));
            double oms = 1.0 - sin_d2;
            double v2 = base;
            if (oms > 0 && cos_d2 > 0) {
                double r_jd = sin_d2 / oms, q = 0.25 * sin_d2 / cos_d2;
                double lim = NP_MIN(NP_MIN(NP_MIN(r_jd * jd * acc, r_jd * p_jd * p_acc), delta * q),
                                    delta_v2[i - 1] * q);
                v2 = NP_MIN(base, lim);
            }
            cap[i] = isnan(v2) ? no_cap : v2;
        }
        delta_v2[i] = delta;
        max_cruise_v2[i] = mc;
        for (int k = 0; k < 4; k++)
            pr[k] = r[k];
        p_acc = acc;
        p_jd = jd;
        p_kin = kin;
    }
}

/* speedopt.firmware.encode._LineLoads's table of m points (m x 11 x 4, see line_caps) from the
   path coefficients a, b, c, k, k2 (m x 4) and the normal-reaction vectors na, nb, nc (m x 4 x 3):
   the dot products as numpy's einsum "ijk,ijk->ij" sums them here (elements 0 and 2, then 1, onto
   0: numpy's own order, which the caller checks once per process, see _LineLoads._table). */
void line_table(long m, const double *a, const double *b, const double *c, const double *k, const double *k2,
                const double *na, const double *nb, const double *nc, double *table)
{
    for (long i = 0; i < m; i++) {
        double *t = table + 44 * i;
        const double *cols[5] = {a, b, c, k, k2};
        for (int q = 0; q < 5; q++)
            for (int e = 0; e < 4; e++)
                t[4 * q + e] = cols[q][4 * i + e];
        const double *pairs[6][2] = {{na, na}, {na, nb}, {na, nc}, {nb, nb}, {nb, nc}, {nc, nc}};
        for (int q = 0; q < 6; q++)
            for (int e = 0; e < 4; e++) {
                const double *u = pairs[q][0] + 12 * i + 3 * e, *w = pairs[q][1] + 12 * i + 3 * e;
                double s = u[0] * w[0] + u[2] * w[2];
                s += u[1] * w[1];
                t[4 * (5 + q) + e] = 0.0 + s;
            }
    }
}

/* numpy.round(x, 3) (multiply by 1000, round half to even, divide by 1000). */
static inline double round3(double x)
{
    return rint(x * 1000.0) / 1000.0;
}

/* speedopt.firmware.encode.ChainEncoder._pieces: the n lines of a cut (of the moves given by
   first_line, moves + 1 values: move i has lines first_line[i] .. first_line[i + 1] - 1) cut into
   pieces, the same operations in the same order as the numpy code.  In: the lines' points p0, p1
   (n x 4, m and rad, machine frame), turns d0, d1, end speeds v0, v1, peak speeds, two-sided caps
   cap, one-way caps one_way (already at least cap), signs, tan(d0 / 2), tan(d1 / 2), the grid
   speeds level0, level1, s at both ends, the G-code offset (4); work: length, frac_end (n each).
   Out (at most 3 n pieces): xyz (mm, 3 decimals), a_deg, frac, feed, accel and accel_two (m/s^2,
   not yet on the grid), kind, sign, tip (x 4) and whole (the line of a piece that is its whole
   line, else -1) per piece; move_start[i]: move i's first piece (moves + 1 values).  Returns the
   number of pieces. */
long cut_pieces(long n, long moves, const long *first_line, const double *p0, const double *p1, const double *d0,
                const double *d1, const double *v0, const double *v1, const double *peak, const double *cap,
                const double *one_way, const double *sign, const double *tan0, const double *tan1,
                const double *level0, const double *level1, const double *s0, const double *s1,
                const double *offset, double min_cut, double end_piece, double corner_margin, double corner2,
                double feed_step, long end_kind, long mono_kind, double *length, double *frac_end, double *xyz,
                double *a_deg, double *frac, double *feed, double *accel, double *accel_two, long *kind,
                double *psign, double *tip, long *whole, long *move_start)
{
    const double r2d = 180.0 / M_PI, d2r = M_PI / 180.0;
    double cum = 0.0;
    for (long l = 0; l < n; l++) {
        double dx = p1[4 * l] - p0[4 * l], dy = p1[4 * l + 1] - p0[4 * l + 1], dz = p1[4 * l + 2] - p0[4 * l + 2];
        length[l] = sqrt(dx * dx + dy * dy + dz * dz);
    }
    /* E in proportion to the written length along each move (by s where a move has none). */
    for (long i = 0; i < moves; i++) {
        long x = first_line[i], y = first_line[i + 1];
        double before = cum;
        for (long l = x; l < y; l++) {
            cum = l == 0 ? length[0] : cum + length[l];
            frac_end[l] = cum;
        }
        double total = cum - before;
        for (long l = x; l < y; l++)
            frac_end[l] = (frac_end[l] - before) / total;
        if (total <= 0) {
            for (long l = x; l < y; l++) {
                if (s1[y - 1] > s0[x]) {
                    double f = (s1[l] - s0[x]) / (s1[y - 1] - s0[x]);
                    frac_end[l] = f < 0.0 ? 0.0 : (f > 1.0 ? 1.0 : f);
                } else {
                    frac_end[l] = 1.0;
                }
            }
        }
        frac_end[y - 1] = 1.0;
    }
    long p = 0, move = 0;
    for (long l = 0; l < n; l++) {
        while (move < moves && first_line[move] == l)
            move_start[move++] = p;
        double ln = length[l];
        double need0 = ln > 0 ? 2.0 * (v0[l] * v0[l]) * tan0[l] / ln : 0.0;
        double need1 = ln > 0 ? 2.0 * (v1[l] * v1[l]) * tan1[l] / ln : 0.0;
        int cut = ln >= min_cut;
        double quarter = 0.25 * ln;
        double eps = end_piece <= quarter ? end_piece : quarter;
        int b0 = 0, b1 = 0;
        for (int round = 0; round < 2; round++) {
            double first = ln - eps * (double)b1, last = ln - eps * (double)b0;
            double f1 = first >= 1e-12 || isnan(first) ? first : 1e-12;
            double l1 = last >= 1e-12 || isnan(last) ? last : 1e-12;
            b0 = (need0 * ln / f1 * corner_margin > cap[l]) && d0[l] > 0 && cut;
            b1 = (need1 * ln / l1 * corner_margin > cap[l]) && d1[l] > 0 && cut;
        }
        double acc0 = corner2 * (level0[l] * level0[l]) * tan0[l] / eps;
        double acc1 = corner2 * (level1[l] * level1[l]) * tan1[l] / eps;
        double fs = (l == first_line[move - 1]) ? 0.0 : frac_end[l - 1];
        int count = 1 + b0 + b1;
        for (int pos = 0; pos < count; pos++, p++) {
            int end0 = b0 && pos == 0, end1 = b1 && pos == count - 1, is_end = end0 || end1;
            double u = end0 ? eps / ln : ((end1 || !b1) ? 1.0 : 1.0 - eps / ln);
            kind[p] = is_end ? end_kind : ((b0 && b1) ? mono_kind : 0);
            double speed = end0 ? level0[l] : (end1 ? level1[l] : peak[l]);
            accel[p] = end0 ? acc0 : (end1 ? acc1 : one_way[l]);
            accel_two[p] = is_end ? accel[p] : cap[l];
            psign[p] = is_end ? 0.0 : sign[l];
            whole[p] = count == 1 ? l : -1;
            frac[p] = fs + u * (frac_end[l] - fs);
            double step = rint(speed * 6e4 / feed_step) * feed_step;
            feed[p] = step >= feed_step || isnan(step) ? step : feed_step;
            double *q = tip + 4 * p;
            for (int c = 0; c < 4; c++) {
                double a = p0[4 * l + c], b = p1[4 * l + c];
                q[c] = a + u * (b - a);
            }
            if (u >= 1.0) {
                for (int c = 0; c < 4; c++)
                    q[c] = p1[4 * l + c];
            } else { /* as written: 0.001 mm, 0.001 deg (ChainEncoder._written) */
                for (int c = 0; c < 3; c++)
                    q[c] = round3((q[c] - offset[c]) * 1e3) * 1e-3 + offset[c];
                q[3] = round3((q[3] - offset[3]) * r2d) * d2r + offset[3];
            }
            for (int c = 0; c < 3; c++)
                xyz[3 * p + c] = round3((q[c] - offset[c]) * 1e3);
            a_deg[p] = (q[3] - offset[3]) * r2d;
        }
    }
    while (move < moves)
        move_start[move++] = p;
    move_start[moves] = p;
    return p;
}

/* cut_pieces with its two-row inputs and its outputs in blocks (fewer arguments to convert): tan
   and level hold tan(d0 / 2), tan(d1 / 2) and level0, level1 (2 x n each); fout the length and
   frac_end work (n each), then xyz (3 size), a_deg, frac, feed, accel, accel_two, sign (size each)
   and tip (4 size), size = 3 n; iout kind and whole (size each), then move_start (moves + 1). */
long cut_pieces_packed(long n, long moves, const long *first_line, const double *p0, const double *p1,
                       const double *d0, const double *d1, const double *v0, const double *v1, const double *peak,
                       const double *cap, const double *one_way, const double *sign, const double *tan,
                       const double *level, const double *s0, const double *s1, const double *offset,
                       double min_cut, double end_piece, double corner_margin, double corner2, double feed_step,
                       long end_kind, long mono_kind, double *fout, long *iout)
{
    long size = 3 * n;
    double *length = fout, *frac_end = fout + n, *xyz = fout + 2 * n, *rest = xyz + 3 * size;
    return cut_pieces(n, moves, first_line, p0, p1, d0, d1, v0, v1, peak, cap, one_way, sign, tan, tan + n, level,
                      level + n, s0, s1, offset, min_cut, end_piece, corner_margin, corner2, feed_step, end_kind,
                      mono_kind, length, frac_end, xyz, rest, rest + size, rest + 2 * size, rest + 3 * size,
                      rest + 4 * size, iout, rest + 5 * size, rest + 6 * size, iout + size, iout + 2 * size);
}

/* The rows of the check of speedopt.firmware.encode.ChainEncoder._violations: the lines whose
   acceleration is above their two-sided cap (from row base) and which speed up from their start
   (first, low = their start speed) or slow down to their end (then, low = their end speed), in
   that order; whether each holds (line_holds on the loads: row i is line slot[i] of a table of
   n_lines lines, line l's inner points from 2 n_lines + first[l], per[l] of them), marked in
   line_bad.  Returns 0, or -2 where the caps alone do not decide a check. */
/* A check's inputs (low, high and x speed and acceleration of one row and side) and its verdict, kept
   from the round before: a check made again on the same bits has the same verdict (line_holds is a
   function of them and of the row's points, which do not change within a release). */
struct check_memo {
    double low, high, x;
    unsigned char known, good;
};

/* The loads of a release's rows, from several tables (each cut batch's, and the rows evaluated
   for the release): `count` sources of five values each in `block`, the addresses of source i's
   table of path coefficients (its lines' ends p0, ends p1, then the points inside, 44 values
   each), of the line of each inner point (ascending) and of each line's length, then its number
   of lines and of inner points.  Row r's line is slot[r] among the sources' lines one after
   another (-1: none). */
struct load_sources {
    const unsigned long *block;
    long count;
    const long *slot;
};

/* Where the line numbered g among the sources' lines is: its source (-1: beyond them), and in
   *line its number there. */
static inline long line_source(const struct load_sources *src, long g, long *line)
{
    for (long s = 0; s < src->count; s++) {
        long lines = (long)src->block[5 * s + 3];
        if (g < lines) {
            *line = g;
            return s;
        }
        g -= lines;
    }
    return -1;
}

/* Line l of source s's inner points: the first's number (returned in *first) and their count, as
   numpy's searchsorted of l and l + 1 in the ascending lines of the points finds them. */
static inline long inner_run(const struct load_sources *src, long s, long l, long *first)
{
    const long *extra = (const long *)src->block[5 * s + 1];
    long k = (long)src->block[5 * s + 4], lo = 0, hi = k;
    while (lo < hi) { /* the first point of a line >= l */
        long mid = lo + (hi - lo) / 2;
        if (extra[mid] < l)
            lo = mid + 1;
        else
            hi = mid;
    }
    long end = lo;
    hi = k;
    while (end < hi) { /* the first of a line >= l + 1 */
        long mid = end + (hi - end) / 2;
        if (extra[mid] < l + 1)
            end = mid + 1;
        else
            hi = mid;
    }
    *first = lo;
    return end - lo;
}

static long check_lines(long n, long base, const long *kind, long end_kind, const double *accel,
                        const double *accel_two, const double *s2, const double *c2, const double *e2,
                        const struct load_sources *src, const double *lims, long *rows, long *points,
                        long *point_line, double *spec, double *gathered, unsigned char *good,
                        unsigned char *line_bad, struct check_memo *memo)
{
    const long *slot = src->slot;
    long nj = 0;
    double *low = spec, *high = spec + 2 * n, *sign = spec + 4 * n, *x = spec + 6 * n, *len = spec + 8 * n;
    long *memo_of = rows + 2 * n; /* (each fresh check's memo entry) */
    for (int side = 0; side < 2; side++)
        for (long i = base; i < n; i++) {
            if (kind[i] == end_kind || !(accel[i] > accel_two[i]))
                continue;
            if (side == 0 ? !(c2[i] > s2[i]) : !(c2[i] > e2[i]))
                continue;
            rows[nj] = i;
            low[nj] = sqrt(side == 0 ? s2[i] : e2[i]) * 1e-3;
            sign[nj] = side == 0 ? 1.0 : -1.0;
            memo_of[nj] = 2 * i + side;
            nj++;
        }
    for (long i = 0; i < n; i++)
        line_bad[i] = 0;
    if (!nj)
        return 0;
    long p = 0, line;
    for (long k = 0; k < nj; k++)
        if (slot[rows[k]] < 0 || line_source(src, slot[rows[k]], &line) < 0)
            return -2; /* (not a row the caller expected to be checked) */
    /* The checks made before on the same bits take their verdicts; the others are compacted to
       the front, in order, for line_holds. */
    long fresh = 0;
    for (long k = 0; k < nj; k++) {
        long i = rows[k];
        double hk = sqrt(c2[i]) * 1e-3, xk = accel[i] * 1e-3, lk = low[k];
        struct check_memo *m = memo + memo_of[k];
        if (m->known && memcmp(&m->low, &lk, sizeof lk) == 0 && memcmp(&m->high, &hk, sizeof hk) == 0
                && memcmp(&m->x, &xk, sizeof xk) == 0) {
            if (!m->good)
                line_bad[i] = 1;
            continue;
        }
        rows[fresh] = i;
        memo_of[fresh] = memo_of[k];
        low[fresh] = lk;
        sign[fresh] = sign[k];
        high[fresh] = hk;
        x[fresh] = xk;
        fresh++;
    }
    if (!fresh)
        return 0;
    /* Each checked line's points gathered from its source's table, in the order of one joined
       table's (every line's two ends, then the points inside): line_holds' verdicts are per point. */
    for (long k = 0; k < fresh; k++) {
        long l, s = line_source(src, slot[rows[k]], &l), m = (long)src->block[5 * s + 3];
        const double *table = (const double *)src->block[5 * s];
        len[k] = ((const double *)src->block[5 * s + 2])[l];
        memcpy(gathered + 44 * p, table + 44 * l, 44 * sizeof(double));
        points[p] = p;
        point_line[p++] = k;
        memcpy(gathered + 44 * p, table + 44 * (m + l), 44 * sizeof(double));
        points[p] = p;
        point_line[p++] = k;
    }
    for (long k = 0; k < fresh; k++) {
        long l, s = line_source(src, slot[rows[k]], &l), m = (long)src->block[5 * s + 3];
        const double *table = (const double *)src->block[5 * s];
        long first, per = inner_run(src, s, l, &first);
        for (long q = 0; q < per; q++) {
            memcpy(gathered + 44 * p, table + 44 * (2 * m + first + q), 44 * sizeof(double));
            points[p] = p;
            point_line[p++] = k;
        }
    }
    if (line_holds(fresh, p, points, point_line, gathered, low, high, sign, x, len, lims[0], lims[1], lims[2],
                   lims[3], lims[4], lims[5], lims[6], lims[7], lims[8], good) != 0)
        return -2;
    for (long k = 0; k < fresh; k++) {
        struct check_memo *m = memo + memo_of[k];
        m->low = low[k];
        m->high = high[k];
        m->x = x[k];
        m->known = 1;
        m->good = good[k];
        if (!good[k])
            line_bad[rows[k]] = 1;
    }
    return 0;
}

/* The rounds of speedopt.firmware.encode.ChainEncoder.release (see _rounds there) on its n rows:
   the end pieces' levels planned, Klipper's look-ahead run on the lines as written (stopping, and
   with both_plans also free at the chain's ends: the lowest starts and ends and highest cruises
   of the two), the rows that break the encoding mended, at most `rounds` times (the last with
   every line at its two-sided cap).  Row data: start and end points (xyz0, xyz1 mm, n x 3; e0,
   e1), F (feed0), accelerations (accel0 and accel_two), kinds, restarts; constants: the nine
   settings of junction_table (after n), the steps (plan share, feed step, 60 / feed step,
   1 + 1e-9) and the nine limits of line_caps, in one block (22 values); the loads as
   struct load_sources has them.  Out (one block of 6 n + 1): feed, accel, the level plan v2 (n + 1) and the
   check's s2, c2, e2 of the last round.  Returns the number of rounds made, -1 when out of
   memory, -2 where the caps alone do not decide a check (the caller's reference code is used
   then). */
long release_rounds(long n, const double *xyz0, const double *e0, const double *xyz1, const double *e1,
                    const double *feed0, const double *accel0, const double *accel_two, const long *kind,
                    const unsigned char *restart, const double *constants, long base, double carry_p,
                    double carry_k, int final, int both_plans, long rounds, long end_kind, long mono_kind,
                    long sources, const unsigned long *source_block, const long *slot, double *out)
{
    const struct load_sources src = {source_block, sources, slot};
    const double *printer = constants, *steps = constants + 9, *lims = constants + 13;
    double *feed = out, *accel = out + n, *v2 = out + 2 * n, *s2 = v2 + n + 1, *c2 = s2 + n, *e2 = c2 + n;
    double *work = malloc(sizeof(double) * 20 * (n + 1));
    long *rows = malloc(sizeof(long) * (4 * n + 1)), *npts = NULL, *pl = NULL;
    unsigned char *flags = malloc(3 * (n + 1));
    struct check_memo *memo = calloc(2 * n + 1, sizeof(struct check_memo));
    long most = 0;
    for (long i = base; i < n; i++) {
        long l, s = slot[i] >= 0 ? line_source(&src, slot[i], &l) : -1;
        if (s >= 0) {
            long first, per = inner_run(&src, s, l, &first);
            if (2 * (2 + per) > 0)
                most += 2 * (2 + per);
        }
    }
    npts = malloc(sizeof(long) * (most + 1));
    pl = malloc(sizeof(long) * (most + 1));
    double *gathered = malloc(sizeof(double) * 44 * (most + 1));
    if (!work || !rows || !flags || !npts || !pl || !memo || !gathered) {
        free(gathered);
        free(memo);
        free(work);
        free(rows);
        free(flags);
        free(npts);
        free(pl);
        return -1;
    }
    double *end_cap = work, *cap = work + (n + 1), *delta = work + 2 * (n + 1), *top = work + 3 * (n + 1),
           *delta2 = work + 4 * (n + 1), *fs = work + 5 * (n + 1), *fc = work + 6 * (n + 1),
           *fe = work + 7 * (n + 1), *f1 = work + 8 * (n + 1), *mono_feed = work + 9 * (n + 1),
           *spec = work + 10 * (n + 1);
    unsigned char *line_bad = flags, *good = flags + (n + 1);
    double share = steps[0], step = steps[1], per_step = steps[2], above = steps[3];
    long made = 0, status = 0;
    for (long i = 0; i < n; i++) {
        end_cap[i] = INFINITY;
        accel[i] = accel0[i];
    }
    for (long attempt = 0; attempt < rounds; attempt++) {
        made = attempt + 1;
        if (attempt == rounds - 1)
            for (long i = 0; i < n; i++)
                accel[i] = kind[i] == end_kind ? accel[i] : accel_two[i];
        for (long i = 0; i < n; i++)
            f1[i] = NP_MIN(feed0[i], end_cap[i]);
        junction_table(n, xyz0, e0, xyz1, e1, f1, accel, printer[0], printer[1], printer[2], printer[3], printer[4],
                       printer[5], printer[6], printer[7], printer[8], cap, delta, top);
        for (long i = 0; i < n; i++)
            delta2[i] = delta[i] * (kind[i] == end_kind ? 0.0 : share);
        level_plan(n, cap, delta2, top, restart, base, carry_p, final, v2);
        for (long i = 0; i < n; i++) {
            feed[i] = feed0[i];
            if (kind[i] == end_kind) {
                double level = floor(sqrt(v2[i]) * per_step * above) * step;
                double low = NP_MIN(level, end_cap[i]);
                feed[i] = NP_MAX(low, step);
            }
        }
        for (long i = 0; i < n; i++)
            if (kind[i] == mono_kind)
                mono_feed[i] = NP_MAX(feed[i == 0 ? n - 1 : i - 1], feed[i + 1]);
        for (long i = 0; i < n; i++)
            if (kind[i] == mono_kind)
                feed[i] = mono_feed[i];
        junction_table(n, xyz0, e0, xyz1, e1, feed, accel, printer[0], printer[1], printer[2], printer[3], printer[4],
                       printer[5], printer[6], printer[7], printer[8], cap, delta, top);
        for (long i = 0; i < n; i++)
            s2[i] = c2[i] = e2[i] = 0.0;
        if (klipper_profile(n, cap, delta, top, restart, base, carry_k, final, 0, s2, c2, e2) != 0) {
            status = -1;
            break;
        }
        if (both_plans) {
            for (long i = 0; i < n; i++)
                fs[i] = fc[i] = fe[i] = 0.0;
            if (klipper_profile(n, cap, delta, top, restart, base, carry_k, 0, 1, fs, fc, fe) != 0) {
                status = -1;
                break;
            }
            for (long i = 0; i < n; i++) {
                s2[i] = NP_MIN(fs[i], s2[i]);
                c2[i] = NP_MAX(fc[i], c2[i]);
                e2[i] = NP_MIN(fe[i], e2[i]);
            }
        }
        if (check_lines(n, base, kind, end_kind, accel, accel_two, s2, c2, e2, &src, lims, rows, npts, pl, spec,
                        gathered, good, line_bad, memo) != 0) {
            status = -2;
            break;
        }
        int any = 0;
        for (long i = base; i < n; i++) {
            int end_bad = kind[i] == end_kind && (c2[i] > s2[i] || c2[i] > e2[i]);
            if (end_bad) {
                double low = sqrt(NP_MIN(s2[i], e2[i])) * per_step;
                end_cap[i] = NP_MAX(floor(low) * step - step, step);
            }
            if (line_bad[i])
                accel[i] = accel_two[i];
            any |= end_bad || line_bad[i];
        }
        if (!any)
            break;
    }
    free(gathered);
    free(memo);
    free(work);
    free(rows);
    free(flags);
    free(npts);
    free(pl);
    return status ? status : made;
}

/* speedopt.firmware.encode.band_split after the samples where the profile's band changes are
   found (change, nc ascending sample numbers; S the profile's s): line l (s0..s1, points p0, p1
   n x 4, turns d0, d1, move owner, chain start first) with long_[l] set is cut at the changes
   strictly between its samples i0[l] and i1[l] that are band_piece before its end and band_piece
   past its last cut (or its start), in order.  Out (at most `capacity` pieces): the pieces' s
   (a, b), points (q0, q1, x 4), turns, owners and chain starts, the same operations as numpy's.
   Returns the number of pieces (0 where nothing is cut: the lines stay as they are), or minus the
   capacity needed where `capacity` is too small. */
long band_pieces(long n, const double *s0, const double *s1, const double *p0, const double *p1, const double *d0,
                 const double *d1, const long *owner, const unsigned char *first, const long *i0, const long *i1,
                 const unsigned char *long_, long nc, const long *change, const double *S, double band_piece,
                 long capacity, double *a, double *b, double *q0, double *q1, double *e0, double *e1,
                 long *owner_out, unsigned char *first_out)
{
    long pieces = 0, cuts = 0, k = 0;
    /* first pass: how many pieces, and whether any line is cut */
    for (int pass = 0; pass < 2; pass++) {
        long p = 0;
        for (long l = 0; l < n; l++) {
            long x = p;
            double since = s0[l];
            if (pass == 1) {
                a[p] = s0[l];
            }
            if (long_[l]) {
                /* change.searchsorted(i0, "right") .. change.searchsorted(i1, "left") */
                long lo = 0, hi = nc;
                while (lo < hi) {
                    long mid = (lo + hi) / 2;
                    if (change[mid] <= i0[l])
                        lo = mid + 1;
                    else
                        hi = mid;
                }
                for (k = lo; k < nc && change[k] < i1[l]; k++) {
                    double c = S[change[k]];
                    if (!(s1[l] - c >= band_piece) || !(c - since >= band_piece))
                        continue;
                    if (pass == 1) {
                        b[p] = c;
                        a[p + 1] = c;
                    }
                    since = c;
                    p++;
                }
            }
            if (pass == 1) {
                b[p] = s1[l];
                double span = s1[l] - s0[l];
                for (long j = x; j <= p; j++) {
                    double u0 = (a[j] - s0[l]) / span, u1 = (b[j] - s0[l]) / span;
                    int last = j == p;
                    for (int c = 0; c < 4; c++) {
                        double from = p0[4 * l + c], to = p1[4 * l + c];
                        q0[4 * j + c] = from + u0 * (to - from);
                        q1[4 * j + c] = last ? to : from + u1 * (to - from);
                    }
                    e0[j] = j == x ? d0[l] : 0.0;
                    e1[j] = last ? d1[l] : 0.0;
                    owner_out[j] = owner[l];
                    first_out[j] = first[l] && j == x;
                }
            }
            p++;
        }
        if (pass == 0) {
            pieces = p;
            cuts = p - n;
            if (cuts == 0)
                return 0;
            if (pieces > capacity)
                return -pieces;
        }
    }
    return pieces;
}

/* speedopt.firmware.encode._LineLoads's points of n lines p0 -> p1 (n x 4): the same operations as
   its numpy code.  length[l] the line's length (xyz), the points' tips (tip, m x 4: the starts,
   the ends, then each line longer than middle_from at 2 half - 1 inner points, half =
   max(ceil(length / step2), 1)) and their directions (dtip: the line's unit direction, 0 for no
   length), extra[k] the line of inner point k.  Returns m, or minus the capacity (points) needed
   where `capacity` is too small. */
long line_points(long n, const double *p0, const double *p1, double step2, double middle_from, long capacity,
                 double *length, double *tip, double *dtip, long *extra)
{
    long m = 2 * n;
    for (long l = 0; l < n; l++) {
        double dx = p1[4 * l] - p0[4 * l], dy = p1[4 * l + 1] - p0[4 * l + 1], dz = p1[4 * l + 2] - p0[4 * l + 2];
        length[l] = sqrt(dx * dx + dy * dy + dz * dz);
        if (length[l] >= middle_from) {
            double half = ceil(length[l] / step2);
            half = half >= 1 || isnan(half) ? half : 1;
            m += 2 * (long)half - 1;
        }
    }
    if (m > capacity)
        return -m;
    long k = 2 * n;
    for (long l = 0; l < n; l++) {
        double d[4], dp[4];
        for (int c = 0; c < 4; c++) {
            d[c] = p1[4 * l + c] - p0[4 * l + c];
            dp[c] = length[l] > 0 ? d[c] / length[l] : 0.0;
            tip[4 * l + c] = p0[4 * l + c];
            tip[4 * (n + l) + c] = p1[4 * l + c];
            dtip[4 * l + c] = dtip[4 * (n + l) + c] = dp[c];
        }
        if (!(length[l] >= middle_from))
            continue;
        double half = ceil(length[l] / step2);
        long h = (long)(half >= 1 || isnan(half) ? half : 1);
        for (long step = 1; step <= 2 * h - 1; step++, k++) {
            double u = (double)step / (2.0 * (double)h);
            for (int c = 0; c < 4; c++) {
                tip[4 * k + c] = p0[4 * l + c] + u * d[c];
                dtip[4 * k + c] = dp[c];
            }
            extra[k - 2 * n] = l;
        }
    }
    return m;
}

/* numpy.interp(x, xp, fp) (xp ascending, k >= 2 values; fp negated with neg): numpy's steps. */
/* numpy.searchsorted(xs, x, side) of ascending xs (k values): right (right != 0) or left. */
static inline long search_sorted(const double *xs, long k, double x, int right)
{
    long lo = 0, hi = k;
    while (lo < hi) {
        long mid = lo + ((hi - lo) >> 1);
        if (right ? xs[mid] <= x : xs[mid] < x)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

/* Whether the k values xs ascend (never fall) and hold no NaN: then search_sorted's comparison
   holds below one index and fails from it on, for any x (NaN too), and that index is its answer
   however it is searched for (search_near). */
static int ascending_clean(const double *xs, long k)
{
    for (long i = 0; i < k; i++)
        if (isnan(xs[i]) || (i && xs[i] < xs[i - 1]))
            return 0;
    return 1;
}

/* search_sorted(xs, k, x, right) on xs that are ascending_clean, searched from the index hint
   outwards, steps doubling, then by bisection: a few comparisons where the queries come in order
   (the lines of a group do), instead of log2 k. */
static inline long search_near(const double *xs, long k, double x, int right, long hint)
{
#define BELOW(i) (right ? xs[i] <= x : xs[i] < x)
    long lo = 0, hi = k, step = 1; /* the answer lies in [lo, hi] */
    hint = hint < 0 ? 0 : hint > k ? k : hint;
    if (hint < k && BELOW(hint)) {
        lo = hint + 1;
        for (;;) {
            long probe = lo + step - 1;
            if (probe >= k)
                break;
            if (!BELOW(probe)) {
                hi = probe;
                break;
            }
            lo = probe + 1;
            step <<= 1;
        }
    } else {
        hi = hint;
        for (;;) {
            long probe = hi - step;
            if (probe < 0)
                break;
            if (BELOW(probe)) {
                lo = probe + 1;
                break;
            }
            hi = probe;
            step <<= 1;
        }
    }
    while (lo < hi) {
        long mid = lo + ((hi - lo) >> 1);
        if (BELOW(mid))
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
#undef BELOW
}

/* numpy.interp(x, xp, fp) (of -fp with neg), j being the last index with xp[j] <= x:
   search_sorted(xp, k, x, 1) - 1, which the caller has found (its search was this function's own,
   the same comparisons in the same order). */
static inline double np_interp_at(double x, long j, long k, const double *xp, const double *fp, int neg)
{
#define FP(j) (neg ? -fp[j] : fp[j])
    if (isnan(x))
        return x;
    if (x > xp[k - 1])
        return FP(k - 1);
    if (x < xp[0])
        return FP(0);
    if (j == k - 1 || xp[j] == x)
        return FP(j);
    double slope = (FP(j + 1) - FP(j)) / (xp[j + 1] - xp[j]);
    double y = slope * (x - xp[j]) + FP(j);
    if (isnan(y)) {
        y = slope * (x - xp[j + 1]) + FP(j + 1);
        if (isnan(y) && FP(j) == FP(j + 1))
            y = FP(j);
    }
    return y;
#undef FP
}

/* numpy.maximum(p, q), flagging where its result could depend on numpy's loop (zeros of both
   signs compared, or a NaN): then *odd is set. */
static inline double np_max_checked(double p, double q, int *odd)
{
    if (isnan(p) || isnan(q) || (p == 0.0 && q == 0.0 && signbit(p) != signbit(q)))
        *odd = 1;
    return NP_MAX(p, q);
}

/* speedopt.firmware.encode.ChainEncoder._group's speeds of n lines s0..s1 on the profile V(S)
   (k >= 2 samples, S ascending): the peak (peak_speeds), the lowest (-peak_speeds on -V), and the
   speeds at both ends (numpy.interp).  Returns 0, or 1 where numpy's result could differ from this
   loop's (a reduction of zeros, NaN; the caller's numpy code is used then). */
static int line_speeds_on(long n, const double *s0, const double *s1, long k, const double *S, const double *V,
                          int clean, double *peak, double *low, double *v0, double *v1)
{
    int odd = 0;
    long h0 = 0, h1 = 0, h2 = 0;
    for (long l = 0; l < n; l++) {
        /* searchsorted(s0, "right") and searchsorted(s1, "left"), and numpy.interp's searches:
           searchsorted(s1, "right") and i0 again (its search is i0's) */
        long i0, i1, j1;
        if (clean) {
            i0 = h0 = search_near(S, k, s0[l], 1, h0);
            i1 = h1 = search_near(S, k, s1[l], 0, h1);
            j1 = h2 = search_near(S, k, s1[l], 1, h2);
        } else {
            i0 = search_sorted(S, k, s0[l], 1);
            i1 = search_sorted(S, k, s1[l], 0);
            j1 = search_sorted(S, k, s1[l], 1);
        }
        for (int neg = 0; neg < 2; neg++) {
            double a = np_interp_at(s0[l], i0 - 1, k, S, V, neg), b = np_interp_at(s1[l], j1 - 1, k, S, V, neg);
            if (!neg) {
                v0[l] = a;
                v1[l] = b;
            }
            double out = np_max_checked(a, b, &odd);
            if (i1 > i0) {
                double m = neg ? -V[i0] : V[i0];
                for (long i = i0 + 1; i < i1; i++) {
                    double v = neg ? -V[i] : V[i];
                    m = np_max_checked(m, v, &odd);
                }
                if (m == 0.0)
                    odd = 1; /* (a maximum of zeros: its sign is the loop's) */
                out = np_max_checked(out, m, &odd);
            }
            if (neg)
                low[l] = -out;
            else
                peak[l] = out;
        }
    }
    return odd;
}

int line_speeds(long n, const double *s0, const double *s1, long k, const double *S, const double *V,
                double *peak, double *low, double *v0, double *v1)
{
    return line_speeds_on(n, s0, s1, k, S, V, ascending_clean(S, k), peak, low, v0, v1);
}

/* speedopt.firmware.encode.ChainEncoder._written: n tip points (n x 4, m and rad, machine frame)
   as the file writes them (0.001 mm, 0.001 deg after the G-code offset), numpy's operations. */
void written_points(long n, const double *p, const double *offset, double *out)
{
    const double r2d = 180.0 / M_PI, d2r = M_PI / 180.0;
    for (long i = 0; i < n; i++) {
        for (int c = 0; c < 3; c++)
            out[4 * i + c] = round3((p[4 * i + c] - offset[c]) * 1e3) * 1e-3 + offset[c];
        out[4 * i + 3] = round3((p[4 * i + 3] - offset[3]) * r2d) * d2r + offset[3];
    }
}

/* One point as written (written_points on a single point). */
static inline void written_one(const double *p, const double *offset, double *out)
{
    written_points(1, p, offset, out);
}

/* ChainEncoder._side_cut for one move ending at b on the polygon side (s_u, p_u) -> (s_w, p_w):
   whether the side is cut there (returned) and the point (numpy's operations). */
static inline int side_cut(double b, double s_u, const double *p_u, double s_w, const double *p_w, double min_piece,
                           double *point)
{
    double lam = s_w > s_u ? (b - s_u) / (s_w - s_u) : 0.0;
    double d[4];
    for (int c = 0; c < 4; c++)
        d[c] = p_w[c] - p_u[c];
    double side = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    for (int c = 0; c < 4; c++)
        point[c] = p_u[c] + lam * d[c];
    double rest = 1.0 - lam;
    double m = lam < rest || isnan(lam) ? lam : rest; /* numpy.minimum (NaN propagates) */
    return m * side >= min_piece;
}

/* speedopt.firmware.encode.ChainEncoder._group_numpy, its first part: the written lines (before
   the band splits) of n moves [a, b] on the polygon with nvert vertices (vs, vp n x 4, vd), the
   same operations in the same order.  restart[i] and arc[i] (move i starts from rest; its end is
   inside a blend), starts and ends (n x 4: its start where it restarts, its end off the blends,
   evaluated).  The last written point before them: have_last, last (s, x, y, z, theta, turn).
   Packed: ab (a, then b), flags (restart, then arc), se (starts, then ends).  Work: work_f
   (10 n), work_i (2 n), work_u (2 n).  Out (capacity lines): out_f rows s0, s1, d0, d1 (4 x
   capacity), out_pts p0, then p1 (2 x capacity x 4), owner, first; after (s, point, turn: 6):
   where the toolhead is after the moves.  Returns the number of lines, or minus the lines needed
   where capacity is too small. */
long group_points(long n, const double *ab, const unsigned char *flags, const double *se, long nvert,
                  const double *vs, const double *vp, const double *vd, int have_last, const double *last,
                  const double *offset, double vertex_eps, double min_piece, long capacity, double *work_f,
                  long *work_i, unsigned char *work_u, double *out_f, double *out_pts, long *owner,
                  unsigned char *first, double *after)
{
    const double *a = ab, *b = ab + n, *starts = se, *ends = se + 4 * n;
    const unsigned char *restart = flags, *arc = flags + n;
    long *lo = work_i, *hi = work_i + n;
    unsigned char *extra = work_u, *has_points = work_u + n;
    double *extra_p = work_f, *out_p = work_f + 4 * n, *out_s = work_f + 8 * n, *out_d = work_f + 9 * n;
    double *s0 = out_f, *s1 = out_f + capacity, *d0 = out_f + 2 * capacity, *d1 = out_f + 3 * capacity;
    double *p0 = out_pts, *p1 = out_pts + 4 * capacity;
    long lines = 0;
    for (long i = 0; i < n; i++) {
        lo[i] = search_sorted(vs, nvert, a[i] + vertex_eps, 1);
        hi[i] = search_sorted(vs, nvert, b[i] + vertex_eps, 1);
        long nv = hi[i] - lo[i];
        extra[i] = !arc[i];
        for (int c = 0; c < 4; c++)
            extra_p[4 * i + c] = ends[4 * i + c];
        if (arc[i] && hi[i] < nvert && nv > 0) { /* the side from the move's last vertex */
            long w = hi[i];
            extra[i] = (unsigned char)side_cut(b[i], vs[w - 1], vp + 4 * (w - 1), vs[w], vp + 4 * w, min_piece,
                                               extra_p + 4 * i);
        }
    }
    for (long i = 0; i < n; i++) {
        long nv = hi[i] - lo[i];
        out_s[i] = b[i];
        out_d[i] = 0.0;
        for (int c = 0; c < 4; c++)
            out_p[4 * i + c] = extra_p[4 * i + c];
        if (!extra[i] && nv > 0) {
            long v = hi[i] - 1;
            out_s[i] = vs[v];
            out_d[i] = vd[v];
            for (int c = 0; c < 4; c++)
                out_p[4 * i + c] = vp[4 * v + c];
        }
        has_points[i] = extra[i] || nv > 0;
    }
    /* Where the toolhead is before each move's points (ChainEncoder._group_numpy's before()),
       kept as the moves are passed: moved (the last move with points), rest (the last restart). */
    long moved = -1, rest = -1;
    for (long i = 0; i <= n; i++) {
        if (i < n && restart[i])
            rest = i;
        double s_u, p_u[4], turn;
        if (rest > moved) {
            s_u = a[rest];
            turn = 0.0;
            for (int c = 0; c < 4; c++)
                p_u[c] = starts[4 * rest + c];
        } else if (moved < 0) {
            s_u = last[0];
            turn = last[5];
            for (int c = 0; c < 4; c++)
                p_u[c] = last[1 + c];
        } else {
            s_u = out_s[moved];
            turn = out_d[moved];
            if (arc[moved])
                written_one(out_p + 4 * moved, offset, p_u);
            else
                for (int c = 0; c < 4; c++)
                    p_u[c] = out_p[4 * moved + c];
        }
        if (i == n) {
            after[0] = s_u;
            for (int c = 0; c < 4; c++)
                after[1 + c] = p_u[c];
            after[5] = turn;
            break;
        }
        /* A move with no vertex of its own ends on the side from the point before it (rare). */
        if (arc[i] && hi[i] < nvert && hi[i] == lo[i]) {
            double point[4];
            if (side_cut(b[i], s_u, p_u, vs[hi[i]], vp + 4 * hi[i], min_piece, point)) {
                extra[i] = has_points[i] = 1;
                for (int c = 0; c < 4; c++)
                    extra_p[4 * i + c] = out_p[4 * i + c] = point[c];
            }
        }
        if (has_points[i])
            moved = i;
        lines += hi[i] - lo[i] + extra[i];
    }
    if (lines > capacity)
        return -lines;
    long l = 0;
    for (long i = 0; i < n; i++) {
        long nv = hi[i] - lo[i], count = nv + extra[i];
        for (long pos = 0; pos < count; pos++, l++) {
            owner[l] = i;
            first[l] = restart[i] && pos == 0;
            if (pos < nv) {
                long v = lo[i] + pos;
                s1[l] = vs[v];
                d1[l] = vd[v];
                written_one(vp + 4 * v, offset, p1 + 4 * l);
            } else {
                s1[l] = b[i];
                d1[l] = 0.0;
                written_one(extra_p + 4 * i, offset, p1 + 4 * l);
            }
        }
    }
    for (l = 0; l < lines; l++) {
        const double *from = l ? p1 + 4 * (l - 1) : (have_last ? last + 1 : starts);
        s0[l] = l ? s1[l - 1] : (have_last ? last[0] : a[0]);
        d0[l] = l ? d1[l - 1] : last[5];
        if (first[l]) {
            s0[l] = a[owner[l]];
            d0[l] = 0.0;
            from = starts + 4 * owner[l];
        }
        for (int c = 0; c < 4; c++)
            p0[4 * l + c] = from[c];
    }
    return lines;
}

/* speedopt.firmware.encode.ChainEncoder._group_numpy, its last part, on the L lines after the band
   splits: the end points as written (again, as the numpy code does), a move's own end off the
   blends as evaluated (ends), the start points (p0: from init, n x 4 starts at a restart), the
   profile's speeds (line_speeds), the written lengths seg, each move's first line (bounds, n + 1)
   and written length (written, numpy's sum).  Returns line_speeds' verdict (0: decided here). */
int group_finish(long L, long n, const double *s1, double *p1, const long *owner, const unsigned char *first,
                 const unsigned char *arc, const double *b, const double *ends, const double *starts,
                 const double *init, const double *offset, const double *s0, long k, const double *S,
                 const double *V, int clean, double *p0, double *peak, double *low, double *v0, double *v1,
                 double *seg, long *bounds, double *written)
{
    for (long l = 0; l < L; l++) {
        long i = owner[l];
        double q[4];
        written_one(p1 + 4 * l, offset, q);
        for (int c = 0; c < 4; c++)
            p1[4 * l + c] = q[c];
        if (!arc[i] && s1[l] == b[i])
            for (int c = 0; c < 4; c++)
                p1[4 * l + c] = ends[4 * i + c];
    }
    for (long l = 0; l < L; l++) {
        const double *from = first[l] ? starts + 4 * owner[l] : (l ? p1 + 4 * (l - 1) : init);
        for (int c = 0; c < 4; c++)
            p0[4 * l + c] = from[c];
        double dx = p1[4 * l] - p0[4 * l], dy = p1[4 * l + 1] - p0[4 * l + 1], dz = p1[4 * l + 2] - p0[4 * l + 2];
        seg[l] = sqrt(dx * dx + dy * dy + dz * dz);
    }
    long l = 0;
    for (long i = 0; i <= n; i++) {
        while (l < L && owner[l] < i)
            l++;
        bounds[i] = l;
    }
    for (long i = 0; i < n; i++)
        written[i] = np_pairwise_sum(seg + bounds[i], bounds[i + 1] - bounds[i]);
    if (k < 2)
        return 1; /* (numpy.interp on fewer than two samples: the caller's numpy code) */
    return line_speeds_on(L, s0, s1, k, S, V, clean, peak, low, v0, v1);
}

/* speedopt.firmware.encode.inside_arcs on a table of segments (kind, s0, seg_length per row; rows
   of part p from first[p], count[p] of them, row_part their parts) of parts at offsets (parts
   values) with lengths: for each of the n values s whether it lies inside a circular segment
   (kind arc_kind) or at a join between two of the same part, the same comparisons as numpy. */
void inside_arcs(long n, const double *s, double eps, long parts, const double *offsets, const double *lengths,
                 const signed char *kind, const double *s0, const double *seg_length, const long *row_part,
                 const long *first, const long *count, long arc_kind, unsigned char *out)
{
    for (long q = 0; q < n; q++) {
        long part = search_sorted(offsets, parts, s[q] - eps, 0) - 1;
        part = part > 0 ? part : 0;
        part = part < parts - 1 ? part : parts - 1;
        double local = s[q] - offsets[part];
        long j = search_sorted(s0 + first[part], count[part], local, 1) - 1;
        j = j > 0 ? j : 0;
        j = j < count[part] - 1 ? j : count[part] - 1;
        long i = first[part] + j, before = i > 0 ? i - 1 : 0;
        int is_arc = kind[i] == arc_kind;
        int inside = is_arc && s0[i] + eps < local && local < s0[i] + seg_length[i] - eps;
        int at_join = fabs(local - s0[i]) <= eps && i > 0 && row_part[before] == part && is_arc
                      && kind[before] == arc_kind;
        out[q] = (inside || at_join) && local >= -eps && local <= lengths[part] + eps;
    }
}

/* speedopt.firmware.encode.ChainEncoder._group_numpy in one call: group_points (into the work
   space), band_split's cuts (band_pieces, at the samples change where the profile's band changes:
   any range of samples that holds every line's), group_finish on the pieces.  Arguments as for
   those (k samples S, V; two_band = 2 band_piece).  Work: work_f (10 n + 12 cap1), work_i (2 n + 3
   cap1), work_u (2 n + 2 cap1).  Out (cap2 pieces): lines_f rows s0, s1, d0, d1, peak, low, v0, v1,
   seg (9 x cap2), lines_p rows p0, p1 (2 x cap2 x 4), owner, first; per move bounds (n + 1) and
   written (n); after (6).  need: the lines and pieces needed.  Returns the number of pieces, -1
   where cap1 or cap2 is too small (see need), or -2 - L where line_speeds did not decide (L
   pieces made: the caller's numpy code makes their speeds). */
long group_lines(long n, const double *ab, const unsigned char *flags, const double *se, long nvert,
                 const double *vs, const double *vp, const double *vd, int have_last, const double *last,
                 const double *offset, double vertex_eps, double min_piece, long k, const double *S,
                 const double *V, long nc, const long *change, double band_piece, double two_band, long cap1,
                 long cap2, double *work_f, long *work_i, unsigned char *work_u, double *lines_f,
                 double *lines_p, long *owner, unsigned char *first, long *bounds, double *written,
                 double *after, long *need)
{
    double *pre_f = work_f + 10 * n, *pre_p = pre_f + 4 * cap1;
    long *pre_owner = work_i + 2 * n, *i0 = pre_owner + cap1, *i1 = i0 + cap1;
    unsigned char *pre_first = work_u + 2 * n, *is_long = pre_first + cap1;
    need[0] = need[1] = 0;
    long lines = group_points(n, ab, flags, se, nvert, vs, vp, vd, have_last, last, offset, vertex_eps, min_piece,
                              cap1, work_f, work_i, work_u, pre_f, pre_p, pre_owner, pre_first, after);
    if (lines < 0) {
        need[0] = -lines;
        return -1;
    }
    need[0] = lines;
    const double *s0 = pre_f, *s1 = pre_f + cap1, *d0 = pre_f + 2 * cap1, *d1 = pre_f + 3 * cap1;
    const double *p0 = pre_p, *p1 = pre_p + 4 * cap1;
    int clean = ascending_clean(S, k); /* (the lines' searches on S then start from the line before's) */
    for (long l = 0; l < lines; l++) {
        i0[l] = clean ? search_near(S, k, s0[l], 1, l ? i0[l - 1] : 0) : search_sorted(S, k, s0[l], 1);
        i1[l] = clean ? search_near(S, k, s1[l], 0, l ? i1[l - 1] : 0) : search_sorted(S, k, s1[l], 0);
        is_long[l] = s1[l] - s0[l] > two_band && i1[l] > i0[l] + 1;
    }
    double *a = lines_f, *b = lines_f + cap2, *e0 = lines_f + 2 * cap2, *e1 = lines_f + 3 * cap2;
    double *q0 = lines_p, *q1 = lines_p + 4 * cap2;
    long pieces = lines ? band_pieces(lines, s0, s1, p0, p1, d0, d1, pre_owner, pre_first, i0, i1, is_long, nc,
                                      change, S, band_piece, cap2, a, b, q0, q1, e0, e1, owner, first) : 0;
    if (pieces < 0 || lines > cap2) {
        need[1] = pieces < 0 ? -pieces : lines;
        return -1;
    }
    if (pieces == 0) { /* nothing cut: the lines as they are */
        pieces = lines;
        for (long l = 0; l < lines; l++) {
            a[l] = s0[l], b[l] = s1[l], e0[l] = d0[l], e1[l] = d1[l];
            owner[l] = pre_owner[l], first[l] = pre_first[l];
            for (int c = 0; c < 4; c++)
                q0[4 * l + c] = p0[4 * l + c], q1[4 * l + c] = p1[4 * l + c];
        }
    }
    need[1] = pieces;
    if (!pieces)
        return 0;
    const double *init = have_last ? last + 1 : se;
    int odd = group_finish(pieces, n, b, q1, owner, first, flags + n, ab + n, se + 4 * n, se, init, offset, a, k, S,
                           V, clean, q0, lines_f + 4 * cap2, lines_f + 5 * cap2, lines_f + 6 * cap2, lines_f + 7 * cap2,
                           lines_f + 8 * cap2, bounds, written);
    return odd ? -2 - pieces : pieces;
}

/* speedopt.firmware.encode.ChainEncoder._rows after the pieces are gathered: the total rows (base
   carried ones first, then the pieces of `moves` moves, count[i] of move i, whose E is e_delta[i]),
   their fractions of E (frac), end points (tip, n x 4, machine frame) and written ends (xyz mm,
   n x 3); carry (with base): the carried row's E at its end and start and its start point (6
   values); opens: the moves that start a chain (they have pieces), with their first points
   (open_tip, x 4).  Out: each row's E at its start and end, start point (x 4) and as written (xyz
   mm, x 3), in that order in `floats` (9 total), restarts and whether it moves as written (a
   restart on a row that does not moves on to the next that does) in `flags` (2 total): the same
   operations in the same order as numpy's. */
void release_rows(long total, long base, long moves, const long *count, const double *e_delta, long opens,
                  const long *open_move, const double *open_tip, const double *frac, const double *tip,
                  const double *xyz, const double *carry, double e_written, const double *offset, double *floats,
                  unsigned char *flags)
{
    double *e_start = floats, *e_end = floats + total, *tip_start = floats + 2 * total,
           *xyz_start = floats + 6 * total;
    unsigned char *restart = flags, *moving = flags + total;
    double e0 = e_written;
    long r = base;
    if (base)
        e_end[0] = carry[0];
    for (long i = 0; i < moves; i++) {
        for (long k = 0; k < count[i]; k++, r++)
            e_end[r] = e0 + frac[r] * e_delta[i];
        e0 = e0 + e_delta[i];
    }
    for (long j = 0; j < total; j++) {
        const double *from = j ? tip + 4 * (j - 1) : (base ? carry + 2 : tip);
        for (int c = 0; c < 4; c++)
            tip_start[4 * j + c] = from[c];
        e_start[j] = j ? e_end[j - 1] : (base ? carry[1] : e_written);
        restart[j] = 0;
    }
    if (opens) {
        long o = 0, row = base;
        for (long i = 0; i < moves && o < opens; i++) {
            if (open_move[o] == i) {
                for (int c = 0; c < 4; c++)
                    tip_start[4 * row + c] = open_tip[4 * o + c];
                restart[row] = 1;
                o++;
            }
            row += count[i];
        }
    }
    for (long j = 0; j < total; j++) {
        int moves_here = j < base;
        for (int c = 0; c < 3; c++) {
            double w = round3((tip_start[4 * j + c] - offset[c]) * 1e3);
            xyz_start[3 * j + c] = w;
            if (w != xyz[3 * j + c])
                moves_here = 1;
        }
        moving[j] = (unsigned char)moves_here;
    }
    for (long j = 0; j < total; j++) {
        if (!restart[j] || moving[j])
            continue;
        for (long q = j + 1; q < total; q++)
            if (moving[q]) {
                restart[q] = 1;
                break;
            }
    }
}

/* speedopt.firmware.encode.polygon_vertices on a table of `rows` segments, its first part: the
   arcs that turn (kind arc_kind, seg_length > 0, omega != 0), in order; each one's largest chord
   angle (chord_angle, or 2 acos where `original` and the polygon of the chord angle would lie more
   than half_tol outside the arc: r wide_factor > half_tol) and chord count (chord_counts: the
   widest chord angle 2 atan where r > 0, else pi); acos and atan are numpy's arccos of
   1 / (1 + half_tol / r') and arctan of min_chord / (2 r') on every row (r' = r where r > 0, else
   1).  Out, per vertex: s (the part's offset, offsets[row_part[row]] or offsets[0], plus the row's
   s0 and sl), sl along the arc, the angle phi there and half its turn (in one block: phi then
   half, count each), d and its row.  Returns the vertex count, -1 where a count is not a number
   numpy would make one of (nothing made), or -2 - count where capacity is too small. */
long polygon_points(long rows, const signed char *kind, long arc_kind, const double *seg_length, const double *omega,
                    const double *r, const double *acos_v, const double *atan_v, int original, double chord_angle,
                    double wide_factor, double half_tol, const double *phi0, const double *s0, const double *offsets,
                    const long *row_part, int per_row, long capacity, double *s, double *sl, double *angles,
                    double *d, long *row)
{
    long total = 0;
    for (int pass = 0; pass < 2; pass++) {
        long at = 0;
        double *phi = angles, *half = angles + total;
        for (long j = 0; j < rows; j++) {
            if (!(kind[j] == arc_kind && seg_length[j] > 0 && fabs(omega[j]) > 0))
                continue;
            double len = seg_length[j], w = omega[j], ra = r[j];
            double turn = fabs(w) * len;
            double dmax = chord_angle;
            if (original && ra > 0 && ra * wide_factor > half_tol)
                dmax = 2 * acos_v[j];
            double widest = ra > 0 ? 2.0 * atan_v[j] : M_PI;
            double v = ceil(turn / NP_MAX(dmax, widest) - 1e-9);
            v = NP_MAX(1.0, v);
            if (!(v >= 1.0 && v < 1e9))
                return -1; /* (NaN or a count beyond reason: numpy's astype(int) makes nonsense of it) */
            long n = (long)v;
            if (turn > dmax && n < 2)
                n = 2;
            if (pass == 0) {
                total += n;
                continue;
            }
            double dv = turn / (double)n, step = len / (double)n;
            double off = offsets[per_row ? row_part[j] : 0];
            for (long k = 0; k < n; k++, at++) {
                double x = ((double)k + 0.5) * step;
                sl[at] = x;
                phi[at] = phi0[j] + w * x;
                half[at] = dv / 2;
                d[at] = dv;
                s[at] = off + s0[j] + x;
                row[at] = j;
            }
        }
        if (pass == 0 && total > capacity)
            return -2 - total;
    }
    return total;
}

/* polygon_vertices' points of its count vertices (rows row, at sl along their arcs; cos and sin of
   their angles, cos of half their turns, numpy's): the circumscribed polygon's vertex, radius
   (r + rr sl) / cos(d / 2) from the arc's centre c along cos e1 + sin e2, plus v sl; theta over
   rotation_radius (count x 4), numpy's operations in its order. */
void polygon_place(long count, const long *row, const double *sl, const double *cos_phi, const double *sin_phi,
                   const double *cos_half, const double *r, const double *rr, const double *c, const double *e1,
                   const double *e2, const double *v, double rotation_radius, double *q)
{
    for (long i = 0; i < count; i++) {
        long j = row[i];
        double rad = (r[j] + rr[j] * sl[i]) / cos_half[i];
        for (int k = 0; k < 4; k++)
            q[4 * i + k] = c[4 * j + k] + rad * (cos_phi[i] * e1[4 * j + k] + sin_phi[i] * e2[4 * j + k])
                           + v[4 * j + k] * sl[i];
        q[4 * i + 3] /= rotation_radius;
    }
}
