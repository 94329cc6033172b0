/* Compiled sampling of a replayed plan (speedopt.firmware.replay).

   replay_samples: the loop form of speedopt.firmware.replay._samples and _tip_states, which stay
   the reference and the fallback: the same formulas in the same order, per sample instead of as
   whole arrays (build without -ffast-math and with -ffp-contract=off).

   Phases (dt s, v0 mm/s, acc mm/s^2, d0 mm into the move, move index, nmid midpoints) become
   nmid + 2 samples each: both ends and the midpoints of nmid equal sub-steps.  Each sample's tip
   position (x y z m, theta rad), velocity and acceleration (tip0, tip1, tip2: (N, 4) each) come
   from the move's start (mm) and axis ratios (per mm), its A angle at both ends (rad) and its
   length (mm); weight is the time a sample stands for (s; 0 at the phase ends).
*/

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
