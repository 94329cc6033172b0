/* TOPP-RA backward and forward passes on linear rows a u + b x + c <= 0 (speedopt).

   The same algorithm and the same floating-point operations, in the same order, as toppra 0.6's
   reachability algorithm with its Seidel solver wrapper (solve_lp1d on), so that the profile is
   bit-identical to toppra's on the same rows.  Build without -ffast-math and with
   -ffp-contract=off (no fused multiply-adds).

   Stage i (0 <= i < n-1) has 2 + 2r rows, in this order:
     0, 1      x_{i+1} within [kmin, kmax] of the next controllable set (x + 2 ds u);
     2 .. r+1  the rows at s_i;
     r+2 ..    the rows just before s_{i+1} (the left rows), moved to stage i's variables:
               (la + 2 ds lb, lb, lc), the interpolation discretisation;
   with the box -VAR_MAX <= u <= VAR_MAX, 0 <= x <= min(xbound_i, VAR_MAX).

   topp_rows_passes builds those rows itself from the grid's coefficients first (point_rows: the
   same operations, in the same order, as speedopt.timing.topp.constraint_rows, so the rows are
   bit-identical to it), so that no (n, r) row matrices are built in Python.
*/

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define TINY 1e-10    /* the solver's tolerances */
#define SMALL 1e-8
#define VAR_MAX 1e8   /* box on u and x */
#define BIG 1e10      /* bounds of the projected 1-variable problems */
#define RA_TINY 1e-8  /* the algorithm's: forward-pass shrink */
#define RA_SMALL 1e-5 /* the algorithm's: start-speed slack */
#define MAX_TRIES 10
/* Whether t = -num / den provably lies beyond the bound (den > 0: t > bound; den < 0: t < bound),
   given q = bound * den rounded: -num beyond q by far more than q's rounding (and any underflow).
   Then fl(t) cannot move the bound either (rounding is monotonic), and the division is skipped.
   TOPP_DIVIDE_ALWAYS (the tests' reference build) divides every row: the same result bit for bit. */
#ifdef TOPP_DIVIDE_ALWAYS
#define BEYOND(neg_num, q) 0
#else
#define BEYOND(neg_num, q) ((neg_num) > (q) + fabs(q) * 1e-12 + 1e-300)
#endif
/* Python's max(p, q) and min(p, q): the first argument unless the second is strictly beyond it
   (which decides what a NaN gives) */
#define PY_MAX(p, q) ((q) > (p) ? (q) : (p))
#define PY_MIN(p, q) ((q) < (p) ? (q) : (p))

typedef struct {
    int ok;
    double x[2];
    long active[2];
} lp_sol;

/* max v0 t subject to a t + (bx x + cx) <= 0, low <= t <= high (v0 <= 0 or about 0: the
   smallest t); the constant of each row is worked out only where the row bounds t. */
static lp_sol lp1(double v0, long m, const double *a, const double *bx, const double *cx, double x, double low,
                  double high) {
    lp_sol s;
    double lo = low, hi = high, t;
    long alo = -1, ahi = -2, i;
    for (i = 0; i < m; i++) {
        if (a[i] > TINY) {
            t = -(bx[i] * x + cx[i]) / a[i];
            if (t < hi) { hi = t; ahi = i; }
        } else if (a[i] < -TINY) {
            t = -(bx[i] * x + cx[i]) / a[i];
            if (t > lo) { lo = t; alo = i; }
        }
    }
    s.ok = !(lo > hi);
    if (fabs(v0) < TINY || v0 < 0) { s.x[0] = lo; s.active[0] = alo; }
    else { s.x[0] = hi; s.active[0] = ahi; }
    return s;
}

/* max v . (u, x) subject to a u + b x + c <= 0 (m rows) and low <= (u, x) <= high; Seidel's
   incremental algorithm, the rows in the order of the warm start hint `warm` first (when it
   names two different rows), then all others in their order. */
#define NO_ROW (-100)  /* no row bounds the projected problem (a failure) */
/* One row (aj, bj, cj) of the projected 1-variable problem on t: each row is a1 t + b1 <= 0 with
   a1 = +-1 (or none), for which lp1's -b1 / a1 is t_j exactly, so its strict min and max are
   taken here in the same order.  A row whose t_j provably cannot move the bound skips its
   division (BEYOND): the same bounds and binding rows, bit for bit.  `code`: the row's index
   (>= 0) or the box bound's (-1 .. -4). */
#define PROJECT(aj, bj, cj, code) do {                                                             \
        den = dt0 * (aj) + dt1 * (bj);                                                             \
        num = (cj) + zp1 * (bj) + zp0 * (aj);                                                      \
        if (den > TINY) {                                                                          \
            q = phi * den;                                                                         \
            if (!BEYOND(-num, q)) { t = -num / den; if (t < phi) { phi = t; pahi = (code); } }     \
        } else if (den < -TINY) {                                                                  \
            q = plo * den;                                                                         \
            if (!BEYOND(-num, q)) { t = -num / den; if (t > plo) { plo = t; palo = (code); } }     \
        } else if (num > SMALL) {                                                                  \
            return s; /* parallel and infeasible */                                                \
        }                                                                                          \
    } while (0)
#define PROJECT_RANGE(from, to) for (j = (from); j < (to); j++) PROJECT(a[j], b[j], c[j], j)

/* The first row i in [from, to) with a[i] u + b[i] x + c[i] < TINY false (NaN included), or `to`:
   the same sums as row by row, four rows at a time in two-lane vectors (each lane rounds as a
   scalar does; no fused multiply-adds). */
typedef double pair __attribute__((vector_size(16)));
static long first_violated(const double *a, const double *b, const double *c, double u, double x, long from,
                           long to) {
    long i = from;
    pair uu = {u, u}, xx = {x, x}, pa, pb, pc, val, val2;
    for (; i + 4 <= to; i += 4) {
        __builtin_memcpy(&pa, a + i, sizeof pa);
        __builtin_memcpy(&pb, b + i, sizeof pb);
        __builtin_memcpy(&pc, c + i, sizeof pc);
        val = pa * uu + pb * xx + pc;
        __builtin_memcpy(&pa, a + i + 2, sizeof pa);
        __builtin_memcpy(&pb, b + i + 2, sizeof pb);
        __builtin_memcpy(&pc, c + i + 2, sizeof pc);
        val2 = pa * uu + pb * xx + pc;
        if (!(val[0] < TINY && val[1] < TINY && val2[0] < TINY && val2[1] < TINY)) break;
    }
    for (; i < to; i++)
        if (!(a[i] * u + b[i] * x + c[i] < TINY)) return i;
    return to;
}

static lp_sol lp2(const double *v, long m, const double *a, const double *b, const double *c,
                  const double *low, const double *high, const long *warm) {
    lp_sol s;
    double cur[2], zp0, zp1, dt0, dt1, v1, den, num, q, t, d2, plo, phi, x1;
    long i, j, g, h, palo, pahi, bound, nseg = 1, from[5], to[5];
    s.ok = 0;
    for (i = 0; i < 2; i++) {
        if (low[i] > high[i]) return s;
        if (v[i] > TINY) { cur[i] = high[i]; s.active[i] = i == 0 ? -2 : -4; }
        else { cur[i] = low[i]; s.active[i] = i == 0 ? -1 : -3; }
    }
    /* the order as ranges of rows: w1, w0, then the others in their order; or all in order */
    from[0] = 0; to[0] = m;
    if (warm[0] >= 0 && warm[0] < m && warm[1] >= 0 && warm[1] < m && warm[0] != warm[1]) {
        long lo_w = warm[0] < warm[1] ? warm[0] : warm[1], hi_w = warm[0] < warm[1] ? warm[1] : warm[0];
        from[0] = warm[1]; to[0] = warm[1] + 1;
        from[1] = warm[0]; to[1] = warm[0] + 1;
        from[2] = 0; to[2] = lo_w;
        from[3] = lo_w + 1; to[3] = hi_w;
        from[4] = hi_w + 1; to[4] = m;
        nseg = 5;
    }
    for (g = 0; g < nseg; g++) {
        for (i = from[g]; i < to[g]; i++) {
            i = first_violated(a, b, c, cur[0], cur[1], i, to[g]);
            if (i == to[g]) break;
            s.active[0] = i;
            d2 = a[i] * a[i] + b[i] * b[i];
            zp0 = -a[i] * c[i] / d2;
            zp1 = -b[i] * c[i] / d2;
            dt0 = -b[i];
            dt1 = a[i];
            v1 = dt0 * v[0] + dt1 * v[1];
            /* the projected problem: the rows before this one in the order, then the box */
            plo = -BIG; phi = BIG; palo = NO_ROW; pahi = NO_ROW;
            for (h = 0; h < g; h++) PROJECT_RANGE(from[h], to[h]);
            PROJECT_RANGE(from[g], i);
            PROJECT(-1, 0, low[0], -1);
            PROJECT(1, 0, -high[0], -2);
            PROJECT(0, -1, low[1], -3);
            PROJECT(0, 1, -high[1], -4);
            if (plo > phi) return s;
            if (fabs(v1) < TINY || v1 < 0) { x1 = plo; bound = palo; }
            else { x1 = phi; bound = pahi; }
            cur[0] = zp0 + x1 * dt0;
            cur[1] = zp1 + x1 * dt1;
            /* a bound of the projected problem itself (no row) counts as a failure */
            if (bound == NO_ROW) return s;
            s.active[1] = bound;
        }
    }
    s.ok = 1;
    s.x[0] = cur[0];
    s.x[1] = cur[1];
    return s;
}

/* Stage i's rows 2.. into (A, B, C): the rows at i, then the left rows at i+1 (see the top). */
static void stage_rows(long i, long r, double two_ds, const double *a, const double *b, const double *c,
                       const long *left_index, const double *la, const double *lb, const double *lc,
                       double *A, double *B, double *C) {
    const double *pa = a + i * r, *pb = b + i * r, *pc = c + i * r, *qa, *qb, *qc;
    long j, li = left_index[i + 1];
    if (li < 0) { qa = a + (i + 1) * r; qb = b + (i + 1) * r; qc = c + (i + 1) * r; }
    else { qa = la + li * r; qb = lb + li * r; qc = lc + li * r; }
    /* + 0.0: toppra multiplies the rows by an identity matrix first, which turns -0 into +0 */
    for (j = 0; j < r; j++) {
        A[j] = pa[j] + 0.0;
        B[j] = pb[j] + 0.0;
        C[j] = pc[j] + 0.0;
        A[r + j] = (qa[j] + two_ds * qb[j]) + 0.0;
        B[r + j] = qb[j] + 0.0;
        C[r + j] = qc[j] + 0.0;
    }
}

/* stage_rows for rows with no -0 (normalised: + 0.0 changes none of them, nor qa + two_ds qb) */
static void stage_rows_normalised(long i, long r, double two_ds, const double *a, const double *b, const double *c,
                                  const long *left_index, const double *la, const double *lb, const double *lc,
                                  double *A, double *B, double *C) {
    const double *qa, *qb, *qc;
    long j, li = left_index[i + 1];
    if (li < 0) { qa = a + (i + 1) * r; qb = b + (i + 1) * r; qc = c + (i + 1) * r; }
    else { qa = la + li * r; qb = lb + li * r; qc = lc + li * r; }
    memcpy(A, a + i * r, sizeof(double) * (size_t)r);
    memcpy(B, b + i * r, sizeof(double) * (size_t)r);
    memcpy(C, c + i * r, sizeof(double) * (size_t)r);
    for (j = 0; j < r; j++) A[r + j] = qa[j] + two_ds * qb[j];
    memcpy(B + r, qb, sizeof(double) * (size_t)r);
    memcpy(C + r, qc, sizeof(double) * (size_t)r);
}

static int passes_impl(long n, long r, const double *s, const double *a, const double *b, const double *c,
                       const long *left_index, const double *la, const double *lb, const double *lc,
                       const double *xbound, double x_start, double x_end, double *K, double *xs, int normalised);

/* Backward pass (controllable sets K, (n, 2)) then forward pass (x = sd^2, (n,)).
   Returns 0: done (x may hold NaN where the forward pass gave up after MAX_TRIES),
   1: a controllable set is empty or not a number (K up to there, zeros before it),
   2: the start speed is not controllable, -1: out of memory. */
int topp_passes(long n, long r, const double *s, const double *a, const double *b, const double *c,
                const long *left_index, const double *la, const double *lb, const double *lc,
                const double *xbound, double x_start, double x_end, double *K, double *xs) {
    return passes_impl(n, r, s, a, b, c, left_index, la, lb, lc, xbound, x_start, x_end, K, xs, 0);
}

static int passes_impl(long n, long r, const double *s, const double *a, const double *b, const double *c,
                       const long *left_index, const double *la, const double *lb, const double *lc,
                       const double *xbound, double x_start, double x_end, double *K, double *xs, int normalised) {
    long m = 2 + 2 * r, i, j, tries = 0;
    long warm_upper[2] = {0, 0}, warm_lower[2] = {0, 0};
    double *A, *B, *C, low[2], high[2], v[2], ds, x_next, u;
    lp_sol hi, lo, fw;
    int status = 0;

    A = malloc(sizeof(double) * (size_t)(3 * m));
    if (A == NULL) return -1;
    B = A + m;
    C = B + m;

    for (i = 0; i < n; i++) { K[2 * i] = 0.0; K[2 * i + 1] = 0.0; }
    K[2 * (n - 1)] = x_end;
    K[2 * (n - 1) + 1] = x_end;
    for (i = n - 2; i >= 0; i--) {
        ds = s[i + 1] - s[i];
        (normalised ? stage_rows_normalised : stage_rows)(i, r, 2 * ds, a, b, c, left_index, la, lb, lc, A + 2, B + 2,
                                                          C + 2);
        A[0] = -2 * ds; B[0] = -1.0; C[0] = K[2 * (i + 1)];
        A[1] = 2 * ds;  B[1] = 1.0;  C[1] = -K[2 * (i + 1) + 1];
        low[0] = -VAR_MAX;
        high[0] = VAR_MAX;
        low[1] = 0.0 > -VAR_MAX ? 0.0 : -VAR_MAX;
        high[1] = VAR_MAX < xbound[i] ? VAR_MAX : xbound[i];
        v[0] = -1e-9; v[1] = 1.0;   /* largest x */
        /* toppra keeps one warm start for objectives minimising x (its "upper" solver) and one
           for those maximising it (the "lower" one) */
        hi = lp2(v, m, A, B, C, low, high, warm_lower);
        if (hi.ok) { warm_lower[0] = hi.active[0]; warm_lower[1] = hi.active[1]; }
        v[0] = 1e-9; v[1] = -1.0;   /* smallest x */
        lo = lp2(v, m, A, B, C, low, high, warm_upper);
        if (lo.ok) { warm_upper[0] = lo.active[0]; warm_upper[1] = lo.active[1]; }
        K[2 * i] = lo.ok ? lo.x[1] : NAN;
        K[2 * i + 1] = hi.ok ? hi.x[1] : NAN;
        if (K[2 * i] < 0) K[2 * i] = 0;
        if (isnan(K[2 * i]) || isnan(K[2 * i + 1])) { status = 1; goto done; }
    }
    if (x_start + RA_SMALL < K[0] || K[1] + RA_SMALL < x_start) { status = 2; goto done; }

    xs[0] = x_start;
    for (i = 0; i < n - 1;) {
        ds = s[i + 1] - s[i];
        (normalised ? stage_rows_normalised : stage_rows)(i, r, 2 * ds, a, b, c, left_index, la, lb, lc, A + 2, B + 2,
                                                          C + 2);
        A[0] = -2 * ds; B[0] = -1.0; C[0] = K[2 * (i + 1)];
        A[1] = 2 * ds;  B[1] = 1.0;  C[1] = -K[2 * (i + 1) + 1];
        if (isnan(xs[i])) { fw.ok = 0; }
        else {
            fw = lp1(2 * ds, m, A, B, C, xs[i], -VAR_MAX, VAR_MAX);  /* largest u at this x */
        }
        if (!fw.ok) {
            if (tries < MAX_TRIES) {
                xs[i] = PY_MAX(xs[i] - RA_TINY, 0.999 * xs[i]);
                tries++;
                continue;
            }
            for (j = i + 1; j < n; j++) xs[j] = NAN;
            break;
        }
        tries = 0;
        u = fw.x[0];
        x_next = xs[i] + 2 * ds * u;
        x_next = PY_MAX(x_next - RA_TINY, 0.9999 * x_next);
        xs[i + 1] = PY_MIN(K[2 * (i + 1) + 1], PY_MAX(K[2 * (i + 1)], x_next));
        i++;
    }
done:
    free(A);
    return status;
}


/* ---- constraint rows from the grid's coefficients (speedopt.timing.topp.constraint_rows) ---- */

#define X_FLOOR 1e-6    /* topp.X_FLOOR */
#define TINY_RATE 1e-9  /* topp.TINY_RATE */
#define MAX_DIRS 16     /* rows per drive and side at most (topp.NORMAL_DIRECTIONS and 4) */

/* numpy's maximum and sign (NaN in, NaN out) */
static double np_max(double p, double q) { return (isnan(p) || isnan(q)) ? NAN : (p >= q ? p : q); }
static double np_sign(double p) { return p > 0 ? 1.0 : (p < 0 ? -1.0 : (p == 0 ? 0.0 : p)); }

typedef struct {
    double force, acceleration;        /* the limits (N, m/s^2), where has_force / has_acceleration */
    double coulomb, viscous;           /* friction: N, N s/m */
    double sat_coulomb, sign_rate3;    /* tanh(3) * coulomb, 3 * sign velocity scale */
    long has_force, has_power, has_acceleration, has_x0;
    long m_dirs, n_rows, r;            /* normal directions, rows per drive and side, rows per point */
    double polygon_mu, normal_mu;      /* mu sec(pi/M) and mu (topp._polygon, friction.normal_coefficient) */
    double power;                      /* the power limit (W), where has_power */
    const double *dirs;                /* (4, m_dirs, 3): each drive's polygon directions */
} row_params;

typedef struct {
    long n;
    const double *a, *b, *c, *k, *k2;  /* (n, 4) */
    const double *na, *nb, *nc;        /* (n, 4, m_dirs): mu sec(pi/M) (d_m . normal coefficients) */
    const unsigned char *reversal;     /* (n, 4): friction may point either way */
    const unsigned char *live;         /* (n, 4): the power row can bind (has_power) */
    const double *x0, *xmax;           /* (n,): tangent points (has_x0), bound on x */
    const double *g0, *g1;             /* (n,): P / sqrt(x) >= g0 + g1 x (has_power) */
    const double *normal_a, *normal_b, *normal_c;  /* (n, 4, 3): where na is NULL, na .. nc from these */
} row_points;

/* One side's force and power blocks of point_rows (nr even), two rows per vector: sa, sb, sc are
   side * (a, b, c); the same operations in the same order as point_rows' scalar loops, lane by
   lane (no fused multiply-adds).  Returns the next row. */
static long side_rows_pairs(const row_params *P, long nr, double sa, double sb, double sc, double w,
                            const double *ua, const double *ub, const double *uc, const double *lb,
                            const double *lc, int on, double ak, double g0, double g1, double z, double *A,
                            double *B, double *C, long q) {
    long j;
    pair SA = {sa, sa}, SB = {sb, sb}, SC = {sc, sc}, W = {w, w}, NW = {1 - w, 1 - w}, Z = {z, z};
    pair ZERO = {0.0, 0.0}, FORCE = {P->force, P->force}, AK = {ak, ak}, G0 = {g0, g0}, G1 = {g1, g1};
    pair OFF_A = {0.0 + z, 0.0 + z}, OFF_C = {-1.0 + z, -1.0 + z};
    pair fa[MAX_DIRS / 2], fb[MAX_DIRS / 2], fc[MAX_DIRS / 2], u, l;
    for (j = 0; j < nr; j += 2) {
        __builtin_memcpy(&u, ua + j, sizeof u);
        fa[j / 2] = SA + W * u - NW * ZERO;
        __builtin_memcpy(&u, ub + j, sizeof u);
        __builtin_memcpy(&l, lb + j, sizeof l);
        fb[j / 2] = SB + W * u - NW * l;
        __builtin_memcpy(&u, uc + j, sizeof u);
        __builtin_memcpy(&l, lc + j, sizeof l);
        fc[j / 2] = SC + W * u - NW * l;
    }
    if (P->has_force)
        for (j = 0; j < nr; j += 2, q += 2) {
            u = fa[j / 2] + Z; __builtin_memcpy(A + q, &u, sizeof u);
            u = fb[j / 2] + Z; __builtin_memcpy(B + q, &u, sizeof u);
            u = (fc[j / 2] - FORCE) + Z; __builtin_memcpy(C + q, &u, sizeof u);
        }
    if (P->has_power)
        for (j = 0; j < nr; j += 2, q += 2) {
            if (on) {
                u = AK * fa[j / 2] + Z; __builtin_memcpy(A + q, &u, sizeof u);
                u = (AK * fb[j / 2] - G1) + Z; __builtin_memcpy(B + q, &u, sizeof u);
                u = (AK * fc[j / 2] - G0) + Z; __builtin_memcpy(C + q, &u, sizeof u);
            } else {
                __builtin_memcpy(A + q, &OFF_A, sizeof u);
                __builtin_memcpy(B + q, &OFF_A, sizeof u);
                __builtin_memcpy(C + q, &OFF_C, sizeof u);
            }
        }
    return q;
}

/* The r rows of point p, in constraint_rows' order: per drive, per side (+, -) its force then its
   power block of n_rows rows each, then the drive's two acceleration rows; z added to each: -0.0
   keeps every value as it is, 0.0 turns -0 into +0 (what the passes add to every row). */
static void point_rows(const row_params *P, const row_points *G, long p, double *A, double *B, double *C,
                       double z) {
    long i, j, l, q = 0, nr = P->n_rows, md = P->m_dirs, nchord = P->has_x0 ? 2 : 1, ncombo = 2 * nchord;
    double ua[MAX_DIRS], ub[MAX_DIRS], uc[MAX_DIRS], lb[MAX_DIRS], lc[MAX_DIRS];
    double fa[MAX_DIRS], fb[MAX_DIRS], fc[MAX_DIRS], opa[MAX_DIRS], opb[MAX_DIRS], opc[MAX_DIRS];
    double cb[2], cc[2], vb[2], vc[2], lbc[4], lcc[4];
    double k, ak, akc, a, b, c, r0 = 0, xf = 0, t, x1, top, slope, side, w, g0 = 0, g1 = 0;
    int s_i;
    if (P->has_x0) {
        xf = np_max(G->x0[p], X_FLOOR);
        r0 = sqrt(xf);
    }
    if (P->has_power) { g0 = G->g0[p]; g1 = G->g1[p]; }
    for (i = 0; i < 4; i++) {
        k = G->k[4 * p + i];
        ak = fabs(k);
        a = G->a[4 * p + i];
        b = G->b[4 * p + i];
        c = G->c[4 * p + i];
        /* friction against the limit: Coulomb, mu |N| by the polygon, viscous by sqrt's tangent */
        for (j = 0; j < md; j++) {
            opa[j] = G->na[(4 * p + i) * md + j];
            opb[j] = G->nb[(4 * p + i) * md + j];
            opc[j] = G->nc[(4 * p + i) * md + j] + P->coulomb;
            if (P->has_x0) {
                opb[j] = opb[j] + P->viscous * ak * 0.5 / r0;
                opc[j] = opc[j] + P->viscous * ak * 0.5 * r0;
            }
        }
        /* the rows cycle through the md directions and the ncombo combinations: each value worked
           out once, then repeated (no integer divisions per row) */
        for (j = 0, l = 0; j < nr; j++, l = l + 1 == md ? 0 : l + 1) { ua[j] = opa[l]; ub[j] = opb[l]; uc[j] = opc[l]; }
        /* friction helping: the Coulomb ramp and the chords of sqrt, every combination a row */
        akc = np_max(ak, TINY_RATE);
        t = P->sign_rate3 / akc;
        x1 = t * t;
        cb[0] = P->sat_coulomb / x1; cc[0] = 0.0 * x1;
        cb[1] = 0.0 * x1;            cc[1] = P->sat_coulomb + 0.0 * x1;
        if (P->has_x0) {
            top = np_max(G->xmax[p], 1.01 * xf);
            slope = (sqrt(top) - r0) / (top - xf);
            vb[0] = 1.0 / r0; vc[0] = 0.0 * r0;
            vb[1] = slope;    vc[1] = r0 - slope * xf;
        } else {
            vb[0] = 0.0 * akc; vc[0] = 0.0 * akc;
        }
        for (l = 0; l < ncombo; l++) {  /* combination l: Coulomb bound l / nchord, chord l % nchord */
            long cl = nchord == 2 ? l >> 1 : l, vl = nchord == 2 ? l & 1 : 0;
            lbc[l] = cb[cl] + P->viscous * akc * vb[vl];
            lcc[l] = cc[cl] + P->viscous * akc * vc[vl];
        }
        for (j = 0, l = 0; j < nr; j++, l = l + 1 == ncombo ? 0 : l + 1) { lb[j] = lbc[l]; lc[j] = lcc[l]; }
        for (s_i = 0; s_i < 2; s_i++) {
            side = s_i == 0 ? 1.0 : -1.0;
            w = (np_sign(k) * side > 0 || G->reversal[4 * p + i]) ? 1.0 : 0.0;
            if ((nr & 1) == 0) {  /* two rows at a time: each lane the scalar operations below */
                q = side_rows_pairs(P, nr, side * a, side * b, side * c, w, ua, ub, uc, lb, lc,
                                    P->has_power && G->live[4 * p + i] != 0, ak, g0, g1, z, A, B, C, q);
                continue;
            }
            for (j = 0; j < nr; j++) {
                fa[j] = side * a + w * ua[j] - (1 - w) * 0.0;
                fb[j] = side * b + w * ub[j] - (1 - w) * lb[j];
                fc[j] = side * c + w * uc[j] - (1 - w) * lc[j];
            }
            if (P->has_force)
                for (j = 0; j < nr; j++, q++) { A[q] = fa[j] + z; B[q] = fb[j] + z; C[q] = (fc[j] - P->force) + z; }
            if (P->has_power) {
                int on = G->live[4 * p + i] != 0;
                for (j = 0; j < nr; j++, q++) {
                    A[q] = (on ? ak * fa[j] : 0.0) + z;
                    B[q] = (on ? ak * fb[j] - g1 : 0.0) + z;
                    C[q] = (on ? ak * fc[j] - g0 : -1.0) + z;
                }
            }
        }
        if (P->has_acceleration) {
            double k2 = G->k2[4 * p + i];
            A[q] = k + z;  B[q] = k2 + z;  C[q] = -P->acceleration + z; q++;
            A[q] = -k + z; B[q] = -k2 + z; C[q] = -P->acceleration + z; q++;
        }
    }
    if (q == 0) { A[0] = 0.0; B[0] = 0.0; C[0] = -1.0; }  /* 0 <= 1: no limit at all */
}

static void build_rows_plus(const row_params *P, const row_points *G, double *A, double *B, double *C, double z) {
    long p, r = P->r;
    for (p = 0; p < G->n; p++) point_rows(P, G, p, A + p * r, B + p * r, C + p * r, z);
}

/* All rows of G's points into (n, r) arrays. */
void build_rows(const row_params *P, const row_points *G, double *A, double *B, double *C) {
    build_rows_plus(P, G, A, B, C, -0.0);
}

/* Per point, what topp._estimate reads of the rows: the smallest -c/b over b > 0 (cap), -c/a over
   a > 0 (u_up) and c/a over a < 0 (u_dn); inf where there is none, NaN as numpy's min gives it.
   Returns -1 when out of memory. */
int row_bounds(const row_params *P, const row_points *G, double *cap, double *u_up, double *u_dn) {
    long p, j, r = P->r;
    double *A = malloc(sizeof(double) * (size_t)(3 * r)), *B, *C, t;
    if (A == NULL) return -1;
    B = A + r;
    C = B + r;
    for (p = 0; p < G->n; p++) {
        double m0 = INFINITY, m1 = INFINITY, m2 = INFINITY;
        point_rows(P, G, p, A, B, C, -0.0);
        for (j = 0; j < r; j++) {
            t = B[j] > 0 ? -C[j] / B[j] : INFINITY;
            if (!isnan(m0) && (isnan(t) || t < m0)) m0 = t;
            t = A[j] > 0 ? -C[j] / A[j] : INFINITY;
            if (!isnan(m1) && (isnan(t) || t < m1)) m1 = t;
            t = A[j] < 0 ? C[j] / A[j] : INFINITY;
            if (!isnan(m2) && (isnan(t) || t < m2)) m2 = t;
        }
        cap[p] = m0;
        u_up[p] = m1;
        u_dn[p] = m2;
    }
    free(A);
    return 0;
}

/* The rows of the grid (right) and of the left side at the points left_index names (see
   topp_passes), built here, then the passes; the same status codes as topp_passes. */
int topp_rows_passes(const row_params *P, const row_points *right, const row_points *left, const double *s,
                     const long *left_index, const double *xbound, double x_start, double x_end,
                     double *K, double *xs) {
    long n = right->n, nl = left->n > 0 ? left->n : 1, r = P->r;
    double *rows = malloc(sizeof(double) * (size_t)(3 * (n + nl) * r));
    int status;
    if (rows == NULL) return -1;
    /* + 0.0 on every row as it is built (what stage_rows adds per stage): -0 becomes +0, nothing else */
    build_rows_plus(P, right, rows, rows + n * r, rows + 2 * n * r, 0.0);
    if (left->n > 0)
        build_rows_plus(P, left, rows + 3 * n * r, rows + 3 * n * r + nl * r, rows + 3 * n * r + 2 * nl * r, 0.0);
    status = passes_impl(n, r, s, rows, rows + n * r, rows + 2 * n * r, left_index, rows + 3 * n * r,
                         rows + 3 * n * r + nl * r, rows + 3 * n * r + 2 * nl * r, xbound, x_start, x_end, K, xs, 1);
    free(rows);
    return status;
}

/* ---- the tangent points from the estimate, then the passes (speedopt.timing.topp.estimated_passes) ---- */

/* numpy's clip, minimum and maximum of float64 (NaN in, NaN out) and Python's min(p, q) */
static double np_clip(double x, double lo, double hi) {
    double m = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(m) ? m : (m < hi ? m : hi);
}
static double np_min(double p, double q) { return (isnan(p) || isnan(q)) ? NAN : (p <= q ? p : q); }
#define UNIT_MAX 1e4  /* topp._estimate_from's clip of the path accelerations at rest */

/* topp._estimate_from: x (n,) from the rows' bounds per point (cap, u_up, u_dn; overwritten). */
static void estimate_from(long n, const double *s, double *cap, double *u_up, double *u_dn, const double *xbound,
                          double x_start, double x_end, double *x) {
    long i;
    double gain, loss, run, t;
    for (i = 0; i < n; i++) {
        cap[i] = np_min(np_max(cap[i], 0.0), xbound[i]);
        u_up[i] = np_clip(u_up[i], 0.0, UNIT_MAX);
        u_dn[i] = np_clip(u_dn[i], 0.0, UNIT_MAX);
    }
    /* forward: gain_i = cumsum of 2 ds u_up (gain_0 = 0), fwd = gain + running min of (start - gain) */
    gain = 0.0;
    run = PY_MIN(cap[0], x_start) - gain;
    x[0] = gain + run;
    for (i = 1; i < n; i++) {
        t = (2 * (s[i] - s[i - 1])) * u_up[i - 1];
        gain = i == 1 ? t : gain + t;
        run = np_min(run, cap[i] - gain);
        x[i] = gain + run;
    }
    /* backward: loss_i = the sum from the end of 2 ds u_dn of the next point (loss_{n-1} = 0) */
    loss = 0.0;
    run = PY_MIN(cap[n - 1], x_end) - loss;
    x[n - 1] = np_min(x[n - 1], loss + run);
    for (i = n - 2; i >= 0; i--) {
        t = (2 * (s[i + 1] - s[i])) * u_dn[i + 1];
        loss = i == n - 2 ? t : loss + t;
        run = np_min(run, cap[i] - loss);
        x[i] = np_min(x[i], loss + run);
    }
}

/* topp._power_tangent at x0 (n points): g0 = c0 / r0, g1 = c1 / r0^3, r0 = sqrt(clip(x0, X_FLOOR, x_creep)) */
static void power_tangent(long n, const double *x0, const double *x_creep, double c0, double c1, double *g0,
                          double *g1) {
    long i;
    double r0;
    for (i = 0; i < n; i++) {
        r0 = sqrt(np_clip(x0[i], X_FLOOR, x_creep[i]));
        g0[i] = c0 / r0;
        g1[i] = c1 / pow(r0, 3.0);
    }
}

/* ---- what the rows are built from, worked out from the grid (speedopt.timing.topp.RowSource) ---- */

/* mu sec(pi/M) (d_m . N) of every point, drive and direction: out (n, 4, m_dirs) from the normal
   reaction coefficients N (n, 4, 3) and the directions dirs (4, m_dirs, 3), each dot product as
   the BLAS's matrix product accumulates it (fused multiply-adds in the order of the three terms;
   speedopt.timing.topp.normal_rows_exact checks that it is, once, before using this). */
#if defined(__x86_64__) || defined(__i386__)
#define FUSED_TARGET __attribute__((target("fma")))  /* the instruction, where the CPU has it */
#define HAS_FUSED() (__builtin_cpu_init(), __builtin_cpu_supports("fma"))
#else
#define FUSED_TARGET
#define HAS_FUSED() 0  /* libm's fma: the instruction itself where the architecture always has it */
#endif
/* The loop, inlined into both callers: into the one built for FMA, fma() becomes the instruction;
   elsewhere it is libm's fma, the same correctly rounded value. */
static inline __attribute__((always_inline)) void normal_rows_loop(long n, const double *N, const double *dirs,
                                                                   double mu, long m_dirs, double *out) {
    long p, i, j;
    for (p = 0; p < n; p++)
        for (i = 0; i < 4; i++) {
            const double *x = N + (4 * p + i) * 3;
            for (j = 0; j < m_dirs; j++) {
                const double *y = dirs + (i * m_dirs + j) * 3;
                out[(4 * p + i) * m_dirs + j] = mu * fma(x[2], y[2], fma(x[1], y[1], x[0] * y[0]));
            }
        }
}

FUSED_TARGET static void normal_rows_fused(long n, const double *N, const double *dirs, double mu,
                                           long m_dirs, double *out) {
    normal_rows_loop(n, N, dirs, mu, m_dirs, out);
}

static void normal_rows_libm(long n, const double *N, const double *dirs, double mu, long m_dirs, double *out) {
    normal_rows_loop(n, N, dirs, mu, m_dirs, out);
}

void normal_rows(long n, const double *N, const double *dirs, double mu, long m_dirs, double *out) {
    if (HAS_FUSED()) normal_rows_fused(n, N, dirs, mu, m_dirs, out);
    else normal_rows_libm(n, N, dirs, mu, m_dirs, out);  /* the same values, more slowly */
}

/* topp.power_speed_bound(...) ** 2 per point: (P / max_i |k_i| (|c_i| + coulomb + mu |N_c,i|))^2 with
   |N| = sqrt((N0^2 + N1^2) + N2^2) as numpy's norm sums it; NaN as numpy's max gives it. */
void creep_bound(long n, const double *c, const double *k, const double *Nc, double coulomb, double mu, double power,
                 double *out) {
    long p, i;
    double best, v, t;
    const double *x;
    for (p = 0; p < n; p++) {
        best = 0.0;
        for (i = 0; i < 4; i++) {
            x = Nc + (4 * p + i) * 3;
            v = fabs(k[4 * p + i]) * ((fabs(c[4 * p + i]) + coulomb) + mu * sqrt((x[0] * x[0] + x[1] * x[1]) + x[2] * x[2]));
            best = i == 0 ? v : np_max(best, v);
        }
        t = power / best;
        out[p] = t * t;
    }
}

/* The polygon rows of G's points into buf (3 n 4 m_dirs) from its raw normal coefficients. */
static void fill_normals(const row_params *P, row_points *G, double *buf) {
    long size = G->n * 4 * P->m_dirs;
    normal_rows(G->n, G->normal_a, P->dirs, P->polygon_mu, P->m_dirs, buf);
    normal_rows(G->n, G->normal_b, P->dirs, P->polygon_mu, P->m_dirs, buf + size);
    normal_rows(G->n, G->normal_c, P->dirs, P->polygon_mu, P->m_dirs, buf + 2 * size);
    G->na = buf;
    G->nb = buf + size;
    G->nc = buf + 2 * size;
}

/* The estimate's tangent points x0 (n,) from the rows of `right` without tangent points (P0), the
   power tangents at them (P1->has_power; x_creep per point of right and of left, or NULL: worked
   out here, creep_bound) into g0, g1 (right) and g0l, g1l (left, at the points redo names; x0l =
   x0 there), then topp_rows_passes with the rows of P1.  Points whose na is NULL get their polygon
   rows here (normal_rows).  The same status codes; -1 when out of memory. */
int topp_estimate_passes(const row_params *P0, const row_params *P1, const row_points *right, const row_points *left,
                         const long *redo, const double *s, const long *left_index, const double *xbound,
                         double x_start, double x_end, const double *x_creep, const double *x_creep_left,
                         double *x0, double *g0, double *g1, double *x0l, double *g0l, double *g1l, double *K,
                         double *xs) {
    long n = right->n, nl = left->n, l, md = P1->m_dirs;
    row_points R = *right, L = *left;
    double *work = malloc(sizeof(double) * (size_t)(3 * n + (n + nl) + 3 * (n + nl) * 4 * md)), *bounds, *creep, *normals;
    int status;
    if (work == NULL) return -1;
    bounds = work;
    creep = bounds + 3 * n;
    normals = creep + n + nl;
    if (R.na == NULL) fill_normals(P1, &R, normals);
    if (L.na == NULL && nl > 0) fill_normals(P1, &L, normals + 3 * n * 4 * md);
    R.x0 = NULL;
    status = row_bounds(P0, &R, bounds, bounds + n, bounds + 2 * n);
    if (status == 0) estimate_from(n, s, bounds, bounds + n, bounds + 2 * n, xbound, x_start, x_end, x0);
    if (status < 0) { free(work); return status; }
    for (l = 0; l < nl; l++) x0l[l] = x0[redo[l]];
    R.x0 = x0;
    L.x0 = x0l;
    if (P1->has_power) {
        if (x_creep == NULL) {
            creep_bound(n, R.c, R.k, R.normal_c, P1->coulomb, P1->normal_mu, P1->power, creep);
            x_creep = creep;
        }
        if (x_creep_left == NULL && nl > 0) {
            creep_bound(nl, L.c, L.k, L.normal_c, P1->coulomb, P1->normal_mu, P1->power, creep + n);
            x_creep_left = creep + n;
        }
        power_tangent(n, x0, x_creep, 1.5 * P1->power, -0.5 * P1->power, g0, g1);
        power_tangent(nl, x0l, x_creep_left, 1.5 * P1->power, -0.5 * P1->power, g0l, g1l);
        R.g0 = g0; R.g1 = g1;
        L.g0 = g0l; L.g1 = g1l;
    }
    status = topp_rows_passes(P1, &R, &L, s, left_index, xbound, x_start, x_end, K, xs);
    free(work);
    return status;
}
