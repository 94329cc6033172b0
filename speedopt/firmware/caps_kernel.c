/* The largest acceleration along straight lines that keeps every drive within its limits (speedopt).

   The loop form of speedopt.firmware.encode._LineLoads.largest (numpy), which stays the reference
   and the fallback: the same formulas, evaluated per point, drive and speed instead of as whole
   arrays.  Build without -ffast-math and with -ffp-contract=off.

   Per point i and drive j (arrays m x 4, C order): path coefficients a, b, c, k, k2 and the dot
   products aa, ab, ac, bb, bc, cc of the drive's normal-reaction vectors N = N1 x + nb sd^2 + nc
   (N1 = na).  Along the line at path speed sd and acceleration x:
     f = a x + beta + mu tanh(k sd / scale) |N|,   beta = b sd^2 + c + coulomb tanh(.) + viscous k sd,
     drive acceleration k x + k2 sd^2.
   Speeds checked: low, high, where b sd^2 + viscous k sd peaks (clipped into [low, high]), and at
   rest (low == 0) also just off it (friction full, in the direction of motion).
   |f| <= L, L = force or power / |k sd| (the lower; none: inf), has its boundary at the roots of
   (a x + beta -+ L)^2 = mu'^2 |N|^2; a root is kept where |f| is at the bound (1e-6 relative).
*/

#include <math.h>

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

/* cap[i]: the largest acceleration of the signs that matter (sign[i] >= 0: speeding up,
   <= 0: slowing down), within [min_accel, max_accel]; broken[i] = 1 where cruising at one of the
   speeds already breaks a limit (the caller searches those by bisection).  force, power, accel:
   the limits, < 0 for none. */
void line_caps(long m, const double *a, const double *b, const double *c, const double *k, const double *k2,
               const double *aa, const double *ab, const double *ac, const double *bb, const double *bc,
               const double *cc, const double *low, const double *high, const double *sign,
               double force, double power, double accel, double coulomb, double mu, double viscous,
               double scale, double min_accel, double max_accel, double *cap, unsigned char *broken)
{
    for (long i = 0; i < m; i++) {
        double up = max_accel, down = max_accel;
        int brk = 0;
        for (int j = 0; j < 4; j++) {
            long e = 4 * i + j;
            double turn = b[e] != 0 ? -viscous * k[e] / (2.0 * b[e]) : 0.0;
            double inner = turn < low[i] ? low[i] : (turn > high[i] ? high[i] : turn);
            double speeds[4] = {low[i], high[i], inner, low[i]};
            int n_speeds = low[i] == 0.0 ? 4 : 3;
            for (int s = 0; s < n_speeds; s++) {
                double sd = speeds[s], qd = k[e] * sd, sd2 = sd * sd;
                double sgn = tanh(qd / scale);
                if (s == 3 && !(sd > 0))
                    sgn = k[e] > 0 ? 1.0 : (k[e] < 0 ? -1.0 : 0.0);
                double bound = force >= 0 ? force : INFINITY;
                if (power >= 0 && qd != 0) {
                    double p = power / fabs(qd);
                    if (p < bound)
                        bound = p;
                }
                if (isfinite(bound)) {
                    double beta = b[e] * sd2 + c[e] + coulomb * sgn + viscous * qd;
                    double mc = mu * sgn;
                    double q1 = ab[e] * sd2 + ac[e];
                    double q0 = (bb[e] * sd2 + 2.0 * bc[e]) * sd2 + cc[e];
                    if (fabs(beta + mc * sqrt(q0)) > bound)
                        brk = 1;
                    bound_roots(a[e], beta, mc, aa[e], q1, q0, bound, &up, &down);
                }
                if (accel >= 0) {
                    double k2sd2 = k2[e] * sd2;
                    if (fabs(k2sd2) > accel)
                        brk = 1;
                    if (k[e] != 0) {
                        double hi = (accel - k2sd2) / k[e], lo = (-accel - k2sd2) / k[e];
                        double top = k[e] > 0 ? hi : lo, bottom = k[e] > 0 ? lo : hi;
                        if (top < up)
                            up = top;
                        if (-bottom < down)
                            down = -bottom;
                    }
                }
            }
        }
        double out = INFINITY;
        if (sign[i] >= 0 && up < out)
            out = up;
        if (sign[i] <= 0 && down < out)
            out = down;
        cap[i] = out < min_accel ? min_accel : (out > max_accel ? max_accel : out);
        broken[i] = (unsigned char)brk;
    }
}
