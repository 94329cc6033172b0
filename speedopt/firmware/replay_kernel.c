/* Compiled sampling of a replayed plan (speedopt.firmware.replay).

   replay_samples: the loop form of speedopt.firmware.replay._samples and _tip_states, which stay
   the reference and the fallback: the same formulas in the same order, per sample instead of as
   whole arrays (build without -ffast-math and with -ffp-contract=off).

   Phases (dt s, v0 mm/s, acc mm/s^2, d0 mm into the move, move index, nmid midpoints) become
   nmid + 2 samples each: both ends and the midpoints of nmid equal sub-steps.  Each sample's tip
   position (x y z m, theta rad), velocity and acceleration (tip0, tip1, tip2: (N, 4) each) come
   from the move's start (mm) and axis ratios (per mm), its A angle at both ends (rad) and its
   length (mm); weight is the time a sample stands for (s; 0 at the phase ends).

   replay_loads: the loads replay_plan takes of each piece's drive states (the column maxima and
   the weights summed where a limit is exceeded), the same operations as its numpy code.
*/

#include <math.h>

void replay_samples(long n_phases, const double *dt, const double *v0, const double *acc, const double *d0,
                    const long *move, const long *nmid, long start_width, const double *start, long axes_width,
                    const double *axes_r, const double *theta, const double *move_d, double off_x, double off_y,
                    double off_z, double *tip0, double *tip1, double *tip2, double *weight)
{
    long at = 0;
    double offset[3] = {off_x, off_y, off_z};
    for (long i = 0; i < n_phases; i++) {
        long n = nmid[i], k = move[i];
        const double *st = start + start_width * k, *r = axes_r + axes_width * k;
        double theta0 = theta[2 * k], theta1 = theta[2 * k + 1], length = move_d[k];
        for (long j = 0; j < n + 2; j++, at++) {
            double frac = j == 0 ? 0.0 : (j == n + 1 ? 1.0 : ((double)j - 0.5) / (double)n);
            weight[at] = (j == 0 || j == n + 1) ? 0.0 : dt[i] / (double)n;
            double tau = frac * dt[i];
            double dist = (d0[i] + v0[i] * tau) + (0.5 * acc[i]) * (tau * tau);
            double speed = v0[i] + acc[i] * tau, accel = acc[i];
            double dth = (theta1 - theta0) / length;
            double *p = tip0 + 4 * at, *v = tip1 + 4 * at, *a = tip2 + 4 * at;
            for (int c = 0; c < 3; c++) {
                p[c] = (st[c] + r[c] * dist) * 1e-3 + offset[c];
                v[c] = r[c] * speed * 1e-3;
                a[c] = r[c] * accel * 1e-3;
            }
            p[3] = theta0 + dth * dist;
            v[3] = dth * speed;
            a[3] = dth * accel;
        }
    }
}

static int is_nan(double x) { return x != x; }

/* replay_plan's loads of one piece of n samples (f, qd, qdd: (n, 4)): per limit (force,
   |f| |qd|, |qd|, |qdd|, in that order) the column maxima (numpy's: NaN propagates) in
   maxima (4 x 4), and, for each limit k with has_limit[k], the sum (ndarray.sum's) of the
   weights of the samples where any drive is above bounds[k] (count[k] of them; sums[k] is
   left alone where none is).  scratch: n doubles. */
void replay_loads(long n, const double *f, const double *qd, const double *qdd, const double *weight,
                  const long *has_limit, const double *bounds, double *maxima, double *sums, long *count,
                  double *scratch)
{
    for (int k = 0; k < 4; k++)
        for (int d = 0; d < 4; d++)
            maxima[4 * k + d] = 0.0;
    for (long i = 0; i < n; i++) {
        for (int d = 0; d < 4; d++) {
            double af = fabs(f[4 * i + d]), av = fabs(qd[4 * i + d]), aa = fabs(qdd[4 * i + d]);
            double v[4] = {af, af * av, av, aa};
            for (int k = 0; k < 4; k++) {
                double *m = maxima + 4 * k + d;
                if (i == 0 || !(*m >= v[k] || is_nan(*m)))
                    *m = v[k];
            }
        }
    }
    for (int k = 0; k < 4; k++) {
        count[k] = 0;
        if (!has_limit[k])
            continue;
        long m = 0;
        for (long i = 0; i < n; i++) {
            int over = 0;
            for (int d = 0; d < 4; d++) {
                double af = fabs(f[4 * i + d]), av = fabs(qd[4 * i + d]), aa = fabs(qdd[4 * i + d]);
                double v = k == 0 ? af : (k == 1 ? af * av : (k == 2 ? av : aa));
                over |= v > bounds[k];
            }
            if (over)
                scratch[m++] = weight[i];
        }
        count[k] = m;
        if (m)
            sums[k] = 0.0 + np_pairwise_sum(scratch, m);
    }
}
