/* Compiled corner blending of a chain of straight moves (speedopt.paths.blend).

   line_chain: the loop form of speedopt.paths.blend._line_chain and _line_join_table (without
   measuring the deviations), which stay the reference and the fallback: the same formulas in the
   same order, per move and per join instead of as whole arrays.  Build without -ffast-math and
   with -ffp-contract=off.  numpy's orders are kept where they matter:
     - a row norm of a (n, 4) array (np.linalg.norm(x, axis=1)) sums the squares in order;
     - np.einsum("ij,ij->i") on (n, 4) rows sums the products as (p0 + p2) + (p1 + p3);
     - np.minimum and the clip ufunc return a NaN operand.
   tan, atan2 and sin are numpy's own loops (the numpy_loops.c prelude), which differ from libm's on
   some machines (SIMD versions); the caller still uses this only after checking that it agrees
   with the reference on this machine (speedopt.paths.blend.compiled_blending_exact).

   Input: n moves, each (start x y z theta, end x y z theta) in metres and radians, row-major (n, 8);
   the theta columns are scaled to q-space (by rotation_radius) in place.
   Output, at offsets into out that are multiples of n (speedopt.paths.blend._OUT, the same list):
   the moves' intervals (n, 2); the prims' (the moves with a length) lengths, directions and
   starts (P, 4); the joins' set-backs, radii, sweeps, deviation bounds, centres and normals
   (P - 1, 4); the segment table's rows (kind in small; length, c, e1, e2, v, r, rr, phi0, omega);
   the cusps; then scratch, the q-space origin (4) and the largest deviation bound (1).  small
   holds the joins' verdicts (n), the segments' kinds (2 n) and scratch (n).
   counts: [prims P, segments, cusps, position among the blends of the largest bound (-1: none),
   first gap (the index of the move that does not start where the one before ends)].
   Returns 0 (done), 1 (a gap: counts[4]), 2 (no path here: no move has a length, or a join is
   degenerate; the move-by-move route decides).
*/

#include <math.h>

#define STRAIGHT 0
#define CUSP 1
#define BLEND 2
#define SCALAR 3
#define LINE 0
#define ARC 1

static double dot_einsum(const double *a, const double *b)
{
    double p0 = a[0] * b[0], p1 = a[1] * b[1], p2 = a[2] * b[2], p3 = a[3] * b[3];
    return (p0 + p2) + (p1 + p3);
}

static double norm_rows(const double *a)
{
    double s = a[0] * a[0];
    s = s + a[1] * a[1];
    s = s + a[2] * a[2];
    s = s + a[3] * a[3];
    return sqrt(s);
}

static double nan_min(double a, double b)
{
    if (isnan(a))
        return a;
    if (isnan(b))
        return b;
    return b < a ? b : a;
}

static double nan_clip(double x, double lo, double hi)
{
    if (isnan(x))
        return x;
    double t = x > lo ? x : lo;
    return t < hi ? t : hi;
}

int line_chain(long n, double *moves, double tolerance, double rotation_radius, double continuity_tol,
               double collinear_angle, double cusp_angle, double min_radius, double *out, signed char *small,
               long *counts)
{
    double *intervals = out, *ln = out + 2 * n, *v = out + 3 * n, *c = out + 7 * n;
    double *jd = out + 11 * n, *jr = out + 12 * n, *jsweep = out + 13 * n, *jdev = out + 14 * n;
    double *jcentre = out + 15 * n, *jnormal = out + 19 * n;
    double *s_length = out + 23 * n, *s_c = out + 25 * n, *s_e1 = out + 33 * n, *s_e2 = out + 41 * n;
    double *s_v = out + 49 * n, *s_r = out + 57 * n, *s_rr = out + 59 * n, *s_phi0 = out + 61 * n;
    double *s_omega = out + 63 * n, *cusps = out + 65 * n, *prim_end = out + 66 * n, *origin = out + 67 * n;
    double *largest_bound = out + 67 * n + 4;
    signed char *verdict = small, *kind = small + n, *is_prim = small + 3 * n;
    long P = 0;

    for (long k = 0; k + 1 < n; k++) {
        const double *end = moves + 8 * k + 4, *next = moves + 8 * (k + 1);
        for (int a = 0; a < 4; a++) {
            if (fabs(end[a] - next[a]) > continuity_tol) {
                counts[4] = k;
                return 1;
            }
        }
    }
    for (long k = 0; k < n; k++) {
        moves[8 * k + 3] *= rotation_radius;
        moves[8 * k + 7] *= rotation_radius;
    }
    /* the prims: moves with a length (their direction, start and length) */
    for (long k = 0; k < n; k++) {
        const double *m = moves + 8 * k;
        double delta[4];
        for (int a = 0; a < 4; a++)
            delta[a] = m[4 + a] - m[a];
        double length = norm_rows(delta);
        is_prim[k] = length > 0;
        if (length > 0) {
            ln[P] = length;
            for (int a = 0; a < 4; a++) {
                v[4 * P + a] = delta[a] / length;
                c[4 * P + a] = m[a];
            }
            P++;
        }
    }
    counts[0] = P;
    if (P == 0)
        return 2;
    /* the joins (_line_join_table) */
    long top = -1, blends = 0;
    double top_bound = 0.0;
    for (long j = 0; j + 1 < P; j++) {
        const double *t1 = v + 4 * j, *t2 = v + 4 * (j + 1);
        double la = ln[j], lb = ln[j + 1], corner[4], w[4], p0[4], p1[4], chord[4], perp[4];
        for (int a = 0; a < 4; a++)
            corner[a] = c[4 * j + a] + t1[a] * la;
        double cosang = nan_clip(dot_einsum(t1, t2), -1.0, 1.0);
        for (int a = 0; a < 4; a++)
            w[a] = t2[a] - cosang * t1[a];
        double angle = np_atan2(norm_rows(w), cosang);
        int blend = (angle >= collinear_angle) && (angle <= cusp_angle);
        double d = nan_min(nan_min(tolerance / np_tan(angle / 4), 0.5 * la), 0.5 * lb);
        for (int a = 0; a < 4; a++) {
            p0[a] = corner[a] - d * t1[a];
            p1[a] = corner[a] + d * t2[a];
        }
        for (int a = 0; a < 4; a++)
            chord[a] = p1[a] - p0[a];
        double along = dot_einsum(chord, t1);
        for (int a = 0; a < 4; a++)
            perp[a] = chord[a] - along * t1[a];
        double h = norm_rows(perp);
        double c2 = dot_einsum(chord, chord);
        double r = c2 / (2 * h);
        double sweep = 2 * np_atan2(h, along);
        int centre_finite = 1;
        for (int a = 0; a < 4; a++) {
            double nn = perp[a] / h;
            jnormal[4 * j + a] = nn;
            jcentre[4 * j + a] = p0[a] + r * nn;
            centre_finite = centre_finite && isfinite(jcentre[4 * j + a]);
        }
        double s = np_sin(0.25 * sweep);
        double dev = 2.0 * r * (s * s);
        int sound = blend && (h > 1e-12 * sqrt(c2)) && isfinite(dev) && centre_finite;
        int verd = sound ? BLEND : SCALAR;
        if ((angle > cusp_angle) || (isfinite(r) && (r < min_radius)))
            verd = CUSP;
        if (angle < collinear_angle)
            verd = STRAIGHT;
        if (verd == SCALAR)
            return 2;
        verdict[j] = (signed char)verd;
        jd[j] = d;
        jr[j] = r;
        jsweep[j] = sweep;
        jdev[j] = dev;
        if (verd == BLEND) {
            if (top < 0 || dev > top_bound) { /* np.argmax: the first largest */
                top = blends;
                top_bound = dev;
            }
            blends++;
        }
    }
    verdict[P - 1] = STRAIGHT;
    counts[3] = top;
    *largest_bound = top_bound;
    /* the segment table (_line_chain): each prim's body, then its blend arc */
    long m = 0, ncusp = 0;
    double s = 0.0, trim_start = 0.0;
    for (long p = 0; p < P; p++) {
        int blended = verdict[p] == BLEND;
        double d = blended ? jd[p] : 0.0;
        int trimmed = (trim_start != 0.0) || (d != 0.0);
        double body_length = trimmed ? (ln[p] - d) - trim_start : ln[p];
        double arc_length = blended ? jr[p] * jsweep[p] : 0.0;
        const double *vp = v + 4 * p, *cp = c + 4 * p;
        if (body_length > 0) {
            kind[m] = LINE;
            s_length[m] = body_length;
            for (int a = 0; a < 4; a++) {
                s_c[4 * m + a] = trimmed ? cp[a] + vp[a] * trim_start : cp[a];
                s_e1[4 * m + a] = 0.0;
                s_e2[4 * m + a] = 0.0;
                s_v[4 * m + a] = vp[a];
            }
            s_r[m] = s_rr[m] = s_phi0[m] = s_omega[m] = 0.0;
            m++;
            s = s + body_length;
        }
        double after_body = s;
        if (blended) {
            kind[m] = ARC;
            s_length[m] = arc_length;
            for (int a = 0; a < 4; a++) {
                s_c[4 * m + a] = jcentre[4 * p + a];
                s_e1[4 * m + a] = -jnormal[4 * p + a];
                s_e2[4 * m + a] = vp[a];
                s_v[4 * m + a] = 0.0;
            }
            s_r[m] = jr[p];
            s_rr[m] = s_phi0[m] = 0.0;
            s_omega[m] = 1.0 / jr[p];
            m++;
            s = s + arc_length;
        }
        if (verdict[p] == CUSP)
            cusps[ncusp++] = after_body;
        prim_end[p] = blended ? after_body + 0.5 * arc_length : after_body;
        trim_start = d;
    }
    /* each move ends where the last prim up to it ends (0 before the first) */
    double before = 0.0;
    for (long k = 0, p = -1; k < n; k++) {
        if (is_prim[k])
            p++;
        double end = p >= 0 ? prim_end[p] : 0.0;
        intervals[2 * k] = before;
        intervals[2 * k + 1] = end;
        before = end;
    }
    for (int a = 0; a < 4; a++)
        origin[a] = moves[a];
    counts[1] = m;
    counts[2] = ncusp;
    return 0;
}

/* tan(x), atan2(y, x) and sin(x) one value at a time, out (3, n): what line_chain uses, for the
   caller's check that they are numpy's here. */
void trig(long n, const double *x, const double *y, double *out)
{
    for (long i = 0; i < n; i++) {
        out[i] = np_tan(x[i]);
        out[n + i] = np_atan2(y[i], x[i]);
        out[2 * n + i] = np_sin(x[i]);
    }
}
