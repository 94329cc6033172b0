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

#include <math.h>
#include <stdlib.h>

static void bound_roots(double a, double beta, double mc, double aa, double q1, double q0, double bound,
                        double *up, double *down)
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
            if ((x > 0 && !(x < *up)) || (x < 0 && !(-x < *down)))
                continue; /* it would not lower the cap of its sign: no need to test it */
            double n2 = (aa * x + 2.0 * q1) * x + q0;
            double f = a * x + beta + mc * sqrt(n2 > 0.0 ? n2 : 0.0);
            if (fabs(f) >= bound * (1.0 - 1e-6)) {
                if (x > 0 && x < *up)
                    *up = x;
                if (x < 0 && -x < *down)
                    *down = -x;
            }
        }
    }
}

/* The limits and friction of line_caps, in one place. */
struct cap_limits {
    double force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel;
};

/* One speed sd of drive e of a point (t: its 44 table values): what the limits allow of the
   acceleration along the line, folded into up and down (the caps for speeding up and slowing
   down), and *brk set where cruising at sd already breaks a limit; off_rest: just off rest
   (friction full in the direction of motion where sd is 0). */
static inline void speed_caps(const double *t, int e, double sd, int off_rest, const struct cap_limits *lim,
                              double *up, double *down, int *brk)
{
    const double *a = t, *b = t + 4, *c = t + 8, *k = t + 12, *k2 = t + 16, *aa = t + 20, *ab = t + 24,
                 *ac = t + 28, *bb = t + 32, *bc = t + 36, *cc = t + 40;
    double qd = k[e] * sd, sd2 = sd * sd;
    double sgn = tanh(qd / lim->scale);
    if (off_rest && !(sd > 0))
        sgn = k[e] > 0 ? 1.0 : (k[e] < 0 ? -1.0 : 0.0);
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
        bound_roots(a[e], beta, mc, aa[e], q1, q0, bound, up, down);
    }
    if (lim->accel >= 0) {
        double k2sd2 = k2[e] * sd2;
        if (fabs(k2sd2) > lim->accel)
            *brk = 1;
        if (k[e] != 0) {
            double hi = (lim->accel - k2sd2) / k[e], lo = (-lim->accel - k2sd2) / k[e];
            double top = k[e] > 0 ? hi : lo, bottom = k[e] > 0 ? lo : hi;
            if (top < *up)
                *up = top;
            if (-bottom < *down)
                *down = -bottom;
        }
    }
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
    for (int e = 0; e < 4; e++) {
        double turn = speed_turn(t, e, lim->viscous);
        double inner = turn < low ? low : (turn > high ? high : turn);
        speed_caps(t, e, low, 0, lim, up, down, brk);
        if (!skip_high)
            speed_caps(t, e, high, 0, lim, up, down, brk);
        if (!(inner == low || inner == high)) /* else the same speed again: the same terms */
            speed_caps(t, e, inner, 0, lim, up, down, brk);
        if (low == 0.0)
            speed_caps(t, e, low, 1, lim, up, down, brk);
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
long line_caps_two(long n, long m, const long *line, const double *table, const double *low, const double *high,
                   const double *sign, const double *length, double force, double power, double accel,
                   double coulomb, double mu, double viscous, double scale, double min_accel, double max_accel,
                   double *cap_rest, double *cap_range)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    long broken = 0;
    for (long l = 0; l < n; l++)
        cap_rest[l] = cap_range[l] = INFINITY;
    for (long i = 0; i < m; i++) {
        const double *t = table + 44 * i;
        long l = line[i];
        double up_h = max_accel, down_h = max_accel, up_r = max_accel, down_r = max_accel;
        double up = max_accel, down = max_accel;
        int brk = 0;
        for (int e = 0; e < 4; e++)
            speed_caps(t, e, high[l], 0, &lim, &up_h, &down_h, &brk);
        range_caps(t, 0.0, high[l], 1, &lim, &up_r, &down_r, &brk);
        range_caps(t, low[l], high[l], 1, &lim, &up, &down, &brk);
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

/* speedopt.firmware.encode._LineLoads.holds on p points of n lines: point k is row point[k] of
   the table and belongs to line line[k] (low, high, sign and the acceleration x per line).
   good[l] = 1 where x[l] is within the cap at every point of line l, or the line has no length.
   Returns the number of points where the cap alone does not decide (cruising breaks a limit, the
   cap is at min_accel, or x is above max_accel): then the caller's reference code is used. */
long line_holds(long n, long p, const long *point, const long *line, const double *table, const double *low,
                const double *high, const double *sign, const double *x, const double *length, double force,
                double power, double accel, double coulomb, double mu, double viscous, double scale,
                double min_accel, double max_accel, unsigned char *good)
{
    struct cap_limits lim = {force, power, accel, coulomb, mu, viscous, scale, min_accel, max_accel};
    long odd = 0;
    for (long l = 0; l < n; l++)
        good[l] = 1;
    for (long k = 0; k < p; k++) {
        long l = line[k];
        double up = max_accel, down = max_accel;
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
