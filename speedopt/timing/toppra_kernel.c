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

/* -O3 on top of the common flags: more inlining and unrolling, the same floating-point operations
   (no fast-math, no contraction: the results do not depend on it) */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("O3")
#endif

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

/* Row folds in vectors, where the processor has AVX2 (topp_vectors; the passes are compiled twice,
   for AVX2 and for any processor, and the library picks at the first call).  The 1-variable
   problems (lp1 and Seidel's projected problems) and the scan for the first violated row take
   eight rows at a time, in two sets of four lanes: each lane does the operations the scalar code
   does for its row, rounding as it does (no fused multiply-adds), and every row divides (the same
   bounds as with the skip of BEYOND, see above).  The strict min / max of each lane keeps its
   first row; the lanes then give the smallest (largest) value and the first row holding it, which
   is what the scalar fold over the rows in order gives (ties keep the earlier row, NaN is never
   taken).  The scalar code is the reference: the tests compare the two bit for bit, and
   TOPP_DIVIDE_ALWAYS builds the scalar code alone. */
#if (defined(__x86_64__) || defined(__i386__)) && !defined(TOPP_DIVIDE_ALWAYS)
#define VECTOR_TARGET 1
/* TOPP_AVX512 (the second build, speedopt.timing.kernel.KERNEL_AVX512, for processors with it):
   the passes' folds and scans compiled for AVX-512 as well: the same four-lane vectors and the
   same operations (EVEX encodings, 32 registers, mask registers for the blends; no fused
   multiply-adds: contraction is off), some 5 % fewer cycles in the passes.  The rows are built
   with AVX2 alone in both builds (faster there). */
#ifdef TOPP_AVX512
#define VECTOR_FN static __attribute__((target("avx2,avx512f,avx512vl,avx512dq")))
#else
#define VECTOR_FN static __attribute__((target("avx2")))
#endif
#define ROWS_FN static __attribute__((target("avx2")))
#else
#define VECTOR_TARGET 0
#endif
typedef double pair __attribute__((vector_size(16)));
typedef double quad __attribute__((vector_size(32)));
typedef long lquad __attribute__((vector_size(32)));
#define LANES 4
#define QUAD(v) ((quad){(v), (v), (v), (v)})
#define LQUAD(v) ((lquad){(v), (v), (v), (v)})
#define IOTA(j) ((lquad){(j), (j) + 1, (j) + 2, (j) + 3})
#define BLEND(mask, p, q) ((quad)(((mask) & (lquad)(p)) | (~(mask) & (lquad)(q))))
#define LBLEND(mask, p, q) (((mask) & (p)) | (~(mask) & (q)))
#define INLINE static inline __attribute__((always_inline))

/* The bounds of a 1-variable problem on t being folded over its rows: the largest lower bound
   lo (from row ilo) and the smallest upper bound hi (row ihi), each kept from the first row that
   gives it (strict comparisons). */
#define NO_ROW (-100)  /* no row bounds the projected problem (a failure) */
typedef struct {
    double lo, hi;
    long ilo, ihi;
} fold1;

/* A stage's rows as three blocks of global row indices [start[k], start[k + 1]): the two rows of
   the next controllable set, the rows at s_i and the left rows at s_{i+1} (see the top), read
   where they are (no copies). */
typedef struct {
    const double *a[3], *b[3], *c[3];
    long start[4];
    double two_ds;  /* where a[2] holds the left rows' own a (moved_a): a[2] + two_ds b[2] is stage i's */
    int moved_a;
} stage;

/* `call` on each block's part of the stage's rows [from, to), in order, with a_, b_, c_ its rows,
   n_ their count and lo_ the global index of the first. */
#define FOR_BLOCKS(S, from, to, call) do {                                                         \
        long k_, lo_, hi_;                                                                         \
        for (k_ = 0; k_ < 3; k_++) {                                                               \
            lo_ = (from) > (S)->start[k_] ? (from) : (S)->start[k_];                               \
            hi_ = (to) < (S)->start[k_ + 1] ? (to) : (S)->start[k_ + 1];                           \
            if (lo_ < hi_) {                                                                       \
                const double *a_ = (S)->a[k_] + (lo_ - (S)->start[k_]);                            \
                const double *b_ = (S)->b[k_] + (lo_ - (S)->start[k_]);                            \
                const double *c_ = (S)->c[k_] + (lo_ - (S)->start[k_]);                            \
                long n_ = hi_ - lo_;                                                               \
                call;                                                                              \
            }                                                                                      \
        }                                                                                          \
    } while (0)

/* lp1's rows a[0 .. n) (indices code0 ..) folded into f: a t + (bx x + cx) <= 0; where `moved`,
   each row's a is a + two_ds bx (stage_at's moved left rows, worked out here as it works them out). */
INLINE void fold_lp1_scalar(fold1 *f, const double *a, const double *bx, const double *cx, long n, long code0,
                            double x, int moved, double two_ds) {
    long i;
    double t, ai;
    for (i = 0; i < n; i++) {
        ai = moved ? a[i] + two_ds * bx[i] : a[i];
        if (ai > TINY) {
            t = -(bx[i] * x + cx[i]) / ai;
            if (t < f->hi) { f->hi = t; f->ihi = code0 + i; }
        } else if (ai < -TINY) {
            t = -(bx[i] * x + cx[i]) / ai;
            if (t > f->lo) { f->lo = t; f->ilo = code0 + i; }
        }
    }
}

/* One row (aj, bj, cj) of the projected 1-variable problem on t: each row is a1 t + b1 <= 0 with
   a1 = +-1 (or none), for which lp1's -b1 / a1 is t_j exactly, so its strict min and max are
   taken here in the same order.  A row whose t_j provably cannot move the bound skips its
   division (BEYOND): the same bounds and binding rows, bit for bit.  `code`: the row's index
   (>= 0) or the box bound's (-1 .. -4).  Returns 0 from the function where the row is parallel
   and infeasible. */
#define PROJECT(aj, bj, cj, code) do {                                                             \
        den = dt0 * (aj) + dt1 * (bj);                                                             \
        num = (cj) + zp1 * (bj) + zp0 * (aj);                                                      \
        if (den > TINY) {                                                                          \
            q = f->hi * den;                                                                       \
            if (!BEYOND(-num, q)) { t = -num / den; if (t < f->hi) { f->hi = t; f->ihi = (code); } } \
        } else if (den < -TINY) {                                                                  \
            q = f->lo * den;                                                                       \
            if (!BEYOND(-num, q)) { t = -num / den; if (t > f->lo) { f->lo = t; f->ilo = (code); } } \
        } else if (num > SMALL) {                                                                  \
            return 0; /* parallel and infeasible */                                                \
        }                                                                                          \
    } while (0)

/* The projected problem's rows a[0 .. n) (indices code0 ..) folded into f: the row (a, b, c) on
   the line (zp0 + t dt0, zp1 + t dt1).  0 where a row is parallel to the line and infeasible
   (then the projected problem is, whatever f holds), else 1. */
INLINE int fold_projected_scalar(fold1 *f, const double *a, const double *b, const double *c, long n, long code0,
                                 double dt0, double dt1, double zp0, double zp1) {
    long j;
    double den, num, q, t;
    for (j = 0; j < n; j++) PROJECT(a[j], b[j], c[j], code0 + j);
    return 1;
}

/* The first row i in a[0 .. n) with a[i] u + b[i] x + c[i] < TINY false (NaN included), or n:
   the same sums as row by row, four rows at a time in two-lane vectors. */
INLINE long first_violated_scalar(const double *a, const double *b, const double *c, double u, double x, long n) {
    long i = 0;
    pair uu = {u, u}, xx = {x, x}, pa, pb, pc, val, val2;
    for (; i + 4 <= n; i += 4) {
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
    for (; i < n; i++)
        if (!(a[i] * u + b[i] * x + c[i] < TINY)) return i;
    return n;
}

#if VECTOR_TARGET
/* Two sets of lanes' bounds into f, as the rows in order would have moved it: per lane the
   smaller (larger) value, the earlier row on a tie, then across the lanes likewise.  A lane no
   row moved holds f's bound and NO_ROW: every row's value in a lane is strictly beyond f's. */
VECTOR_FN void fold_lanes(fold1 *f, quad PLO, lquad ILO, quad PHI, lquad IHI, quad PLO2, lquad ILO2, quad PHI2,
                          lquad IHI2) {
    lquad m = (PHI2 < PHI) | ((PHI2 == PHI) & (IHI2 < IHI));
    double lo, hi;
    long ilo, ihi, k;
    PHI = BLEND(m, PHI2, PHI);
    IHI = LBLEND(m, IHI2, IHI);
    m = (PLO2 > PLO) | ((PLO2 == PLO) & (ILO2 < ILO));
    PLO = BLEND(m, PLO2, PLO);
    ILO = LBLEND(m, ILO2, ILO);
    lo = PLO[0]; hi = PHI[0]; ilo = ILO[0]; ihi = IHI[0];
    for (k = 1; k < LANES; k++) {
        if (PHI[k] < hi || (PHI[k] == hi && IHI[k] < ihi)) { hi = PHI[k]; ihi = IHI[k]; }
        if (PLO[k] > lo || (PLO[k] == lo && ILO[k] < ilo)) { lo = PLO[k]; ilo = ILO[k]; }
    }
    if (hi < f->hi) { f->hi = hi; f->ihi = ihi; }
    if (lo > f->lo) { f->lo = lo; f->ilo = ilo; }
}

/* One lane set's step of a fold: the values T4 of rows J bound from above where UP, from below
   where DN (masks), strictly. */
#define LANE_STEP(T4, UP, DN, J, PLO, ILO, PHI, IHI) do {                                          \
        lquad upm_ = (UP) & ((T4) < PHI), dnm_ = (DN) & ((T4) > PLO);                              \
        PHI = BLEND(upm_, T4, PHI);                                                                \
        IHI = LBLEND(upm_, J, IHI);                                                                \
        PLO = BLEND(dnm_, T4, PLO);                                                                \
        ILO = LBLEND(dnm_, J, ILO);                                                                \
    } while (0)

VECTOR_FN void fold_lp1_vector(fold1 *f, const double *a, const double *bx, const double *cx, long n, long code0,
                               double x, int moved, double two_ds) {
    long i = 0;
    if (n >= 2 * LANES) {
        quad X = QUAD(x), PLO = QUAD(f->lo), PHI = QUAD(f->hi), PLO2 = PLO, PHI2 = PHI, va, vb, vc, t4;
        quad TWO_DS = QUAD(two_ds);
        lquad ILO = LQUAD(NO_ROW), IHI = ILO, ILO2 = ILO, IHI2 = ILO, J = IOTA(code0), J2 = J + LQUAD(LANES);
        for (; i + 2 * LANES <= n; i += 2 * LANES, J += LQUAD(2 * LANES), J2 += LQUAD(2 * LANES)) {
            __builtin_memcpy(&va, a + i, sizeof va);
            __builtin_memcpy(&vb, bx + i, sizeof vb);
            __builtin_memcpy(&vc, cx + i, sizeof vc);
            if (moved) va = va + TWO_DS * vb;
            t4 = -(vb * X + vc) / va;
            LANE_STEP(t4, va > QUAD(TINY), va < QUAD(-TINY), J, PLO, ILO, PHI, IHI);
            __builtin_memcpy(&va, a + i + LANES, sizeof va);
            __builtin_memcpy(&vb, bx + i + LANES, sizeof vb);
            __builtin_memcpy(&vc, cx + i + LANES, sizeof vc);
            if (moved) va = va + TWO_DS * vb;
            t4 = -(vb * X + vc) / va;
            LANE_STEP(t4, va > QUAD(TINY), va < QUAD(-TINY), J2, PLO2, ILO2, PHI2, IHI2);
        }
        fold_lanes(f, PLO, ILO, PHI, IHI, PLO2, ILO2, PHI2, IHI2);
    }
    fold_lp1_scalar(f, a + i, bx + i, cx + i, n - i, code0 + i, x, moved, two_ds);
}

/* One lane set's step of a projected fold: rows a + off .. of four, their parallel infeasible
   rows or'ed into BAD. */
#define PROJECT_STEP(off, J, PLO, ILO, PHI, IHI) do {                                              \
        quad va_, vb_, vc_, d_, n_, t_;                                                           \
        lquad up_, dn_;                                                                            \
        __builtin_memcpy(&va_, a + j + (off), sizeof va_);                                         \
        __builtin_memcpy(&vb_, b + j + (off), sizeof vb_);                                         \
        __builtin_memcpy(&vc_, c + j + (off), sizeof vc_);                                         \
        d_ = DT0 * va_ + DT1 * vb_;                                                                \
        n_ = vc_ + ZP1 * vb_ + ZP0 * va_;                                                          \
        t_ = -n_ / d_;                                                                             \
        up_ = d_ > QUAD(TINY);                                                                     \
        dn_ = d_ < QUAD(-TINY);                                                                    \
        bad |= ~(up_ | dn_) & (n_ > QUAD(SMALL));                                                  \
        LANE_STEP(t_, up_, dn_, J, PLO, ILO, PHI, IHI);                                            \
    } while (0)

VECTOR_FN int fold_projected_vector(fold1 *f, const double *a, const double *b, const double *c, long n, long code0,
                                    double dt0, double dt1, double zp0, double zp1) {
    long j = 0;
    if (n >= 2 * LANES) {
        quad DT0 = QUAD(dt0), DT1 = QUAD(dt1), ZP0 = QUAD(zp0), ZP1 = QUAD(zp1);
        quad PLO = QUAD(f->lo), PHI = QUAD(f->hi), PLO2 = PLO, PHI2 = PHI;
        lquad ILO = LQUAD(NO_ROW), IHI = ILO, ILO2 = ILO, IHI2 = ILO, J = IOTA(code0), J2 = J + LQUAD(LANES);
        lquad bad = LQUAD(0);
        for (; j + 2 * LANES <= n; j += 2 * LANES, J += LQUAD(2 * LANES), J2 += LQUAD(2 * LANES)) {
            PROJECT_STEP(0, J, PLO, ILO, PHI, IHI);
            PROJECT_STEP(LANES, J2, PLO2, ILO2, PHI2, IHI2);
        }
        /* a parallel infeasible row anywhere fails the problem: where, and what the other rows
           gave, does not matter */
        if (__builtin_ia32_movmskpd256((quad)bad)) return 0;
        fold_lanes(f, PLO, ILO, PHI, IHI, PLO2, ILO2, PHI2, IHI2);
    }
    return fold_projected_scalar(f, a + j, b + j, c + j, n - j, code0 + j, dt0, dt1, zp0, zp1);
}

VECTOR_FN long first_violated_vector(const double *a, const double *b, const double *c, double u, double x, long n) {
    long i = 0;
    quad uu = QUAD(u), xx = QUAD(x), pa, pb, pc, p2, q2, r2;
    lquad ok;
    for (; i + 2 * LANES <= n; i += 2 * LANES) {
        __builtin_memcpy(&pa, a + i, sizeof pa);
        __builtin_memcpy(&pb, b + i, sizeof pb);
        __builtin_memcpy(&pc, c + i, sizeof pc);
        __builtin_memcpy(&p2, a + i + LANES, sizeof p2);
        __builtin_memcpy(&q2, b + i + LANES, sizeof q2);
        __builtin_memcpy(&r2, c + i + LANES, sizeof r2);
        ok = (pa * uu + pb * xx + pc < QUAD(TINY)) & (p2 * uu + q2 * xx + r2 < QUAD(TINY));
        if (__builtin_ia32_movmskpd256((quad)ok) != 15) break;
    }
    for (; i < n; i++)
        if (!(a[i] * u + b[i] * x + c[i] < TINY)) return i;
    return n;
}
#endif

/* The folds, in vectors where vec (a constant where the passes are compiled) */
INLINE void fold_lp1_rows(fold1 *f, const double *a, const double *bx, const double *cx, long n, long code0, double x,
                          int moved, double two_ds, int vec) {
#if VECTOR_TARGET
    if (vec) { fold_lp1_vector(f, a, bx, cx, n, code0, x, moved, two_ds); return; }
#endif
    (void)vec;
    fold_lp1_scalar(f, a, bx, cx, n, code0, x, moved, two_ds);
}

INLINE int fold_projected_rows(fold1 *f, const double *a, const double *b, const double *c, long n, long code0,
                               double dt0, double dt1, double zp0, double zp1, int vec) {
#if VECTOR_TARGET
    if (vec) return fold_projected_vector(f, a, b, c, n, code0, dt0, dt1, zp0, zp1);
#endif
    (void)vec;
    return fold_projected_scalar(f, a, b, c, n, code0, dt0, dt1, zp0, zp1);
}

INLINE long first_violated(const double *a, const double *b, const double *c, double u, double x, long n, int vec) {
#if VECTOR_TARGET
    if (vec) return first_violated_vector(a, b, c, u, x, n);
#endif
    (void)vec;
    return first_violated_scalar(a, b, c, u, x, n);
}

/* max v0 t subject to a t + (bx x + cx) <= 0 (the stage's rows), low <= t <= high (v0 <= 0 or
   about 0: the smallest t). */
INLINE lp_sol lp1(double v0, const stage *S, double x, double low, double high, int vec) {
    lp_sol s;
    fold1 f = {low, high, -1, -2};
    FOR_BLOCKS(S, 0, S->start[3], fold_lp1_rows(&f, a_, b_, c_, n_, lo_, x, S->moved_a && k_ == 2, S->two_ds, vec));
    s.ok = !(f.lo > f.hi);
    if (fabs(v0) < TINY || v0 < 0) { s.x[0] = f.lo; s.active[0] = f.ilo; }
    else { s.x[0] = f.hi; s.active[0] = f.ihi; }
    return s;
}

/* The box rows of the projected problem, after its rows (see lp2). */
INLINE int fold_box(fold1 *f, const double *low, const double *high, double dt0, double dt1, double zp0, double zp1) {
    double den, num, q, t;
    PROJECT(-1, 0, low[0], -1);
    PROJECT(1, 0, -high[0], -2);
    PROJECT(0, -1, low[1], -3);
    PROJECT(0, 1, -high[1], -4);
    return 1;
}

/* first_violated over the stage's rows [from, to): the global index, or to */
INLINE long stage_first_violated(const stage *S, double u, double x, long from, long to, int vec) {
    FOR_BLOCKS(S, from, to, {
        long at_ = first_violated(a_, b_, c_, u, x, n_, vec);
        if (at_ < n_) return lo_ + at_;
    });
    return to;
}

/* max v . (u, x) subject to a u + b x + c <= 0 (the stage's rows) and low <= (u, x) <= high;
   Seidel's incremental algorithm, the rows in the order of the warm start hint `warm` first (when
   it names two different rows), then all others in their order. */
INLINE lp_sol lp2(const double *v, const stage *S, const double *low, const double *high, const long *warm, int vec) {
    lp_sol s;
    double cur[2], zp0, zp1, dt0, dt1, v1, d2, x1, ai, bi, ci;
    long i, g, h, bound, m = S->start[3], nseg = 1, from[5], to[5], blk;
    fold1 f;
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
            i = stage_first_violated(S, cur[0], cur[1], i, to[g], vec);
            if (i == to[g]) break;
            s.active[0] = i;
            blk = i < S->start[1] ? 0 : i < S->start[2] ? 1 : 2;
            ai = S->a[blk][i - S->start[blk]];
            bi = S->b[blk][i - S->start[blk]];
            ci = S->c[blk][i - S->start[blk]];
            d2 = ai * ai + bi * bi;
            zp0 = -ai * ci / d2;
            zp1 = -bi * ci / d2;
            dt0 = -bi;
            dt1 = ai;
            v1 = dt0 * v[0] + dt1 * v[1];
            /* the projected problem: the rows before this one in the order, then the box */
            f.lo = -BIG; f.hi = BIG; f.ilo = NO_ROW; f.ihi = NO_ROW;
            for (h = 0; h <= g; h++) {
                long end = h < g ? to[h] : i;
                FOR_BLOCKS(S, from[h], end, {
                    if (!fold_projected_rows(&f, a_, b_, c_, n_, lo_, dt0, dt1, zp0, zp1, vec)) return s;
                });
            }
            if (!fold_box(&f, low, high, dt0, dt1, zp0, zp1)) return s;
            if (f.lo > f.hi) return s;
            if (fabs(v1) < TINY || v1 < 0) { x1 = f.lo; bound = f.ilo; }
            else { x1 = f.hi; bound = f.ihi; }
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

/* Stage i's blocks (see stage): the rows of the next controllable set in K2 (set by the caller),
   the rows at i, and the left rows at i+1 with their a moved to stage i's variables in A (r); or,
   where `fold_moves` (for lp1, which reads each row once), with their own a, which lp1's fold
   moves as it reads it (the same values, without A stored and read back). */
INLINE void stage_at(stage *S, long i, long r, double two_ds, const double *a, const double *b, const double *c,
                     const long *left_index, const double *la, const double *lb, const double *lc, const double *K2,
                     double *A, int fold_moves, int vec) {
    const double *qa, *qb, *qc;
    long j = 0, li = left_index[i + 1];
    if (li < 0) { qa = a + (i + 1) * r; qb = b + (i + 1) * r; qc = c + (i + 1) * r; }
    else { qa = la + li * r; qb = lb + li * r; qc = lc + li * r; }
    S->two_ds = two_ds;
    S->moved_a = fold_moves;
    if (fold_moves) j = r;  /* (A is not made) */
    else if (vec) {  /* four at a time, each lane the scalar operations */
        quad TWO_DS = QUAD(two_ds), u, w;
        for (; j + LANES <= r; j += LANES) {
            __builtin_memcpy(&u, qa + j, sizeof u);
            __builtin_memcpy(&w, qb + j, sizeof w);
            u = u + TWO_DS * w;
            __builtin_memcpy(A + j, &u, sizeof u);
        }
    }
    for (; j < r; j++) A[j] = qa[j] + two_ds * qb[j];
    S->a[0] = K2; S->b[0] = K2 + 2; S->c[0] = K2 + 4;
    S->a[1] = a + i * r; S->b[1] = b + i * r; S->c[1] = c + i * r;
    S->a[2] = fold_moves ? qa : A; S->b[2] = qb; S->c[2] = qc;
    S->start[0] = 0; S->start[1] = 2; S->start[2] = 2 + r; S->start[3] = 2 + 2 * r;
}

/* Backward pass (controllable sets K, (n, 2)) then forward pass (x = sd^2, (n,)) on rows with no
   -0 (normalised: + 0.0, which toppra's product with an identity matrix adds, changes none of
   them, nor qa + two_ds qb).  The status codes of topp_passes. */
INLINE int passes_impl(long n, long r, const double *s, const double *a, const double *b, const double *c,
                       const long *left_index, const double *la, const double *lb, const double *lc,
                       const double *xbound, double x_start, double x_end, double *K, double *xs, int vec) {
    long i, j, tries = 0;
    long warm_upper[2] = {0, 0}, warm_lower[2] = {0, 0};
    double *A, K2[6], low[2], high[2], v[2], ds, x_next, u;
    lp_sol hi, lo, fw;
    stage S;
    int status = 0;

    A = malloc(sizeof(double) * (size_t)(r > 0 ? r : 1));
    if (A == NULL) return -1;

    for (i = 0; i < n; i++) { K[2 * i] = 0.0; K[2 * i + 1] = 0.0; }
    K[2 * (n - 1)] = x_end;
    K[2 * (n - 1) + 1] = x_end;
    for (i = n - 2; i >= 0; i--) {
        ds = s[i + 1] - s[i];
        stage_at(&S, i, r, 2 * ds, a, b, c, left_index, la, lb, lc, K2, A, 0, vec);
        K2[0] = -2 * ds; K2[2] = -1.0; K2[4] = K[2 * (i + 1)];
        K2[1] = 2 * ds;  K2[3] = 1.0;  K2[5] = -K[2 * (i + 1) + 1];
        low[0] = -VAR_MAX;
        high[0] = VAR_MAX;
        low[1] = 0.0 > -VAR_MAX ? 0.0 : -VAR_MAX;
        high[1] = VAR_MAX < xbound[i] ? VAR_MAX : xbound[i];
        v[0] = -1e-9; v[1] = 1.0;   /* largest x */
        /* toppra keeps one warm start for objectives minimising x (its "upper" solver) and one
           for those maximising it (the "lower" one) */
        hi = lp2(v, &S, low, high, warm_lower, vec);
        if (hi.ok) { warm_lower[0] = hi.active[0]; warm_lower[1] = hi.active[1]; }
        v[0] = 1e-9; v[1] = -1.0;   /* smallest x */
        lo = lp2(v, &S, low, high, warm_upper, vec);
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
        stage_at(&S, i, r, 2 * ds, a, b, c, left_index, la, lb, lc, K2, A, 1, vec);
        K2[0] = -2 * ds; K2[2] = -1.0; K2[4] = K[2 * (i + 1)];
        K2[1] = 2 * ds;  K2[3] = 1.0;  K2[5] = -K[2 * (i + 1) + 1];
        if (isnan(xs[i])) { fw.ok = 0; }
        else {
            fw = lp1(2 * ds, &S, xs[i], -VAR_MAX, VAR_MAX, vec);  /* largest u at this x */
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

#if VECTOR_TARGET
VECTOR_FN int passes_vector(long n, long r, const double *s, const double *a, const double *b, const double *c,
                            const long *left_index, const double *la, const double *lb, const double *lc,
                            const double *xbound, double x_start, double x_end, double *K, double *xs) {
    return passes_impl(n, r, s, a, b, c, left_index, la, lb, lc, xbound, x_start, x_end, K, xs, 1);
}
#endif

static int passes_scalar(long n, long r, const double *s, const double *a, const double *b, const double *c,
                         const long *left_index, const double *la, const double *lb, const double *lc,
                         const double *xbound, double x_start, double x_end, double *K, double *xs) {
    return passes_impl(n, r, s, a, b, c, left_index, la, lb, lc, xbound, x_start, x_end, K, xs, 0);
}

static int vector_level = -1;  /* -1: not chosen yet; 0: scalar; 1: AVX2 vectors */

/* Whether the processor has AVX-512 F, VL and DQ (what the TOPP_AVX512 build's vector code needs). */
int topp_cpu_avx512(void) {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq");
#else
    return 0;
#endif
}

/* The passes' code: want < 0 the default (the AVX2 vectors where the processor has them), 0 the
   scalar code, 1 the vectors where the processor has them.  Returns the one in effect (0 or 1). */
int topp_vectors(int want) {
    vector_level = vector_choice(want, VECTOR_TARGET);
#ifdef TOPP_AVX512
    if (vector_level > 0 && !topp_cpu_avx512()) vector_level = 0;  /* (the AVX-512 build on a processor without) */
#endif
    return vector_level;
}

static int passes_normalised(long n, long r, const double *s, const double *a, const double *b, const double *c,
                             const long *left_index, const double *la, const double *lb, const double *lc,
                             const double *xbound, double x_start, double x_end, double *K, double *xs) {
    if (vector_level < 0) topp_vectors(-1);
#if VECTOR_TARGET
    if (vector_level > 0)
        return passes_vector(n, r, s, a, b, c, left_index, la, lb, lc, xbound, x_start, x_end, K, xs);
#endif
    return passes_scalar(n, r, s, a, b, c, left_index, la, lb, lc, xbound, x_start, x_end, K, xs);
}

/* Backward pass (controllable sets K, (n, 2)) then forward pass (x = sd^2, (n,)) on the rows
   a, b, c (n, r) and the left rows la, lb, lc at the points left_index names (-1: none).
   Returns 0: done (x may hold NaN where the forward pass gave up after MAX_TRIES),
   1: a controllable set is empty or not a number (K up to there, zeros before it),
   2: the start speed is not controllable, -1: out of memory. */
int topp_passes(long n, long r, const double *s, const double *a, const double *b, const double *c,
                const long *left_index, const double *la, const double *lb, const double *lc,
                const double *xbound, double x_start, double x_end, double *K, double *xs) {
    long i, nl = 0, size;
    double *rows;
    int status;
    for (i = 0; i < n; i++) if (left_index[i] + 1 > nl) nl = left_index[i] + 1;
    size = (n + nl) * r;
    rows = malloc(sizeof(double) * (size_t)(3 * size > 0 ? 3 * size : 1));
    if (rows == NULL) return -1;
    /* + 0.0 on every row: -0 becomes +0 (toppra's product with an identity matrix), nothing else */
    for (i = 0; i < n * r; i++) {
        rows[i] = a[i] + 0.0;
        rows[size + i] = b[i] + 0.0;
        rows[2 * size + i] = c[i] + 0.0;
    }
    for (i = 0; i < nl * r; i++) {
        rows[n * r + i] = la[i] + 0.0;
        rows[size + n * r + i] = lb[i] + 0.0;
        rows[2 * size + n * r + i] = lc[i] + 0.0;
    }
    status = passes_normalised(n, r, s, rows, rows + size, rows + 2 * size, left_index, rows + n * r,
                               rows + size + n * r, rows + 2 * size + n * r, xbound, x_start, x_end, K, xs);
    free(rows);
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

/* One side's force and power blocks of point_rows, LANES rows per vector of type VEC (nr a
   multiple of LANES; SPLAT(v): v in every lane): sa, sb, sc are side * (a, b, c); the same
   operations in the same order as point_rows' scalar loops, lane by lane (no fused multiply-adds).
   Returns the next row.  Written once for pairs (side_rows_pairs) and, where the passes run in
   vectors, quads (side_rows_quads). */
#define SIDE_ROWS(QUALIFIER, NAME, VEC, LANES, SPLAT)                                                       \
QUALIFIER long NAME(const row_params *P, long nr, double sa, double sb, double sc, double w, const double *ua, \
                    const double *ub, const double *uc, const double *lb, const double *lc, int on, double ak, \
                    double g0, double g1, double z, double *A, double *B, double *C, long q) {               \
    long j;                                                                                                  \
    VEC SA = SPLAT(sa), SB = SPLAT(sb), SC = SPLAT(sc), W = SPLAT(w), NW = SPLAT(1 - w), Z = SPLAT(z);      \
    VEC ZERO = SPLAT(0.0), FORCE = SPLAT(P->force), AK = SPLAT(ak), G0 = SPLAT(g0), G1 = SPLAT(g1);         \
    VEC OFF_A = SPLAT(0.0 + z), OFF_C = SPLAT(-1.0 + z);                                                     \
    VEC fa[MAX_DIRS / LANES], fb[MAX_DIRS / LANES], fc[MAX_DIRS / LANES], u, l;                              \
    for (j = 0; j < nr; j += LANES) {                                                                        \
        __builtin_memcpy(&u, ua + j, sizeof u);                                                              \
        fa[j / LANES] = SA + W * u - NW * ZERO;                                                              \
        __builtin_memcpy(&u, ub + j, sizeof u);                                                              \
        __builtin_memcpy(&l, lb + j, sizeof l);                                                              \
        fb[j / LANES] = SB + W * u - NW * l;                                                                 \
        __builtin_memcpy(&u, uc + j, sizeof u);                                                              \
        __builtin_memcpy(&l, lc + j, sizeof l);                                                              \
        fc[j / LANES] = SC + W * u - NW * l;                                                                 \
    }                                                                                                        \
    if (P->has_force)                                                                                        \
        for (j = 0; j < nr; j += LANES, q += LANES) {                                                        \
            u = fa[j / LANES] + Z; __builtin_memcpy(A + q, &u, sizeof u);                                    \
            u = fb[j / LANES] + Z; __builtin_memcpy(B + q, &u, sizeof u);                                    \
            u = (fc[j / LANES] - FORCE) + Z; __builtin_memcpy(C + q, &u, sizeof u);                          \
        }                                                                                                    \
    if (P->has_power)                                                                                        \
        for (j = 0; j < nr; j += LANES, q += LANES) {                                                        \
            if (on) {                                                                                        \
                u = AK * fa[j / LANES] + Z; __builtin_memcpy(A + q, &u, sizeof u);                           \
                u = (AK * fb[j / LANES] - G1) + Z; __builtin_memcpy(B + q, &u, sizeof u);                    \
                u = (AK * fc[j / LANES] - G0) + Z; __builtin_memcpy(C + q, &u, sizeof u);                    \
            } else {                                                                                         \
                __builtin_memcpy(A + q, &OFF_A, sizeof u);                                                   \
                __builtin_memcpy(B + q, &OFF_A, sizeof u);                                                   \
                __builtin_memcpy(C + q, &OFF_C, sizeof u);                                                   \
            }                                                                                                \
        }                                                                                                    \
    return q;                                                                                                \
}

#define PAIR(v) ((pair){(v), (v)})
SIDE_ROWS(static, side_rows_pairs, pair, 2, PAIR)
SIDE_ROWS(INLINE, side_rows_quads, quad, 4, QUAD)

/* The r rows of point p, in constraint_rows' order: per drive, per side (+, -) its force then its
   power block of n_rows rows each, then the drive's two acceleration rows; z added to each: -0.0
   keeps every value as it is, 0.0 turns -0 into +0 (what the passes add to every row). */
INLINE void point_rows_impl(const row_params *P, const row_points *G, long p, double *A, double *B, double *C,
                            double z, int vec) {
    long i, j, l, q = 0, nr = P->n_rows, md = P->m_dirs, nchord = P->has_x0 ? 2 : 1, ncombo = 2 * nchord;
    double ua[MAX_DIRS], ub[MAX_DIRS], uc[MAX_DIRS], lb[MAX_DIRS], lc[MAX_DIRS];
    double fa[MAX_DIRS], fb[MAX_DIRS], fc[MAX_DIRS], opa[MAX_DIRS], opb[MAX_DIRS], opc[MAX_DIRS];
    double cb[2], cc[2], vb[2], vc[2], lbc[4], lcc[4];
    double k, ak, akc, a, b, c, r0 = 0, xf = 0, t, x1, top, slope = 0, side, w, g0 = 0, g1 = 0, up_b, up_c;
    double inv_r0 = 0, chord_c = 0, x1v[4], cb0v[4], upbv[4];
    const double *pua, *pub, *puc;
    int s_i;
    if (P->has_x0) {  /* what is the same for every drive, worked out once */
        xf = np_max(G->x0[p], X_FLOOR);
        r0 = sqrt(xf);
        top = np_max(G->xmax[p], 1.01 * xf);
        slope = (sqrt(top) - r0) / (top - xf);
        inv_r0 = 1.0 / r0;
        chord_c = r0 - slope * xf;
    }
    if (P->has_power) { g0 = G->g0[p]; g1 = G->g1[p]; }
    if (vec) {  /* the drives' divisions below, the four drives as the lanes of one division each */
        const double *kp = G->k + 4 * p;
        quad ak4 = {fabs(kp[0]), fabs(kp[1]), fabs(kp[2]), fabs(kp[3])};
        quad akc4 = {np_max(ak4[0], TINY_RATE), np_max(ak4[1], TINY_RATE), np_max(ak4[2], TINY_RATE),
                     np_max(ak4[3], TINY_RATE)};
        quad t4 = QUAD(P->sign_rate3) / akc4, x14 = t4 * t4, cb04 = QUAD(P->sat_coulomb) / x14;
        __builtin_memcpy(x1v, &x14, sizeof x14);
        __builtin_memcpy(cb0v, &cb04, sizeof cb04);
        if (P->has_x0) {
            quad upb4 = ((QUAD(P->viscous) * ak4) * QUAD(0.5)) / QUAD(r0);
            __builtin_memcpy(upbv, &upb4, sizeof upb4);
        }
    }
    for (i = 0; i < 4; i++) {
        k = G->k[4 * p + i];
        ak = fabs(k);
        a = G->a[4 * p + i];
        b = G->b[4 * p + i];
        c = G->c[4 * p + i];
        /* friction against the limit: Coulomb, mu |N| by the polygon, viscous by sqrt's tangent */
        if (vec && md == nr && (nr & 3) == 0) {
            /* the same sums four at a time, loaded and stored as the vectors that read them: rows
               written as single values and read back as vectors stall the processor (its store
               forwarding fails) */
            const double *na = G->na + (4 * p + i) * md, *nb = G->nb + (4 * p + i) * md;
            const double *nc = G->nc + (4 * p + i) * md;
            quad va, vb, vc, coulomb = QUAD(P->coulomb);
            if (P->has_x0) {
                quad add_b = QUAD(upbv[i]), add_c = QUAD(P->viscous * ak * 0.5 * r0);
                for (j = 0; j < md; j += LANES) {
                    __builtin_memcpy(&va, na + j, sizeof va);
                    __builtin_memcpy(&vb, nb + j, sizeof vb);
                    __builtin_memcpy(&vc, nc + j, sizeof vc);
                    vb = vb + add_b;
                    vc = (vc + coulomb) + add_c;
                    __builtin_memcpy(opa + j, &va, sizeof va);
                    __builtin_memcpy(opb + j, &vb, sizeof vb);
                    __builtin_memcpy(opc + j, &vc, sizeof vc);
                }
            } else
                for (j = 0; j < md; j += LANES) {
                    __builtin_memcpy(&va, na + j, sizeof va);
                    __builtin_memcpy(&vb, nb + j, sizeof vb);
                    __builtin_memcpy(&vc, nc + j, sizeof vc);
                    vc = vc + coulomb;
                    __builtin_memcpy(opa + j, &va, sizeof va);
                    __builtin_memcpy(opb + j, &vb, sizeof vb);
                    __builtin_memcpy(opc + j, &vc, sizeof vc);
                }
        } else if (P->has_x0) {
            up_b = P->viscous * ak * 0.5 / r0;
            up_c = P->viscous * ak * 0.5 * r0;
            for (j = 0; j < md; j++) {
                opa[j] = G->na[(4 * p + i) * md + j];
                opb[j] = G->nb[(4 * p + i) * md + j] + up_b;
                opc[j] = (G->nc[(4 * p + i) * md + j] + P->coulomb) + up_c;
            }
        } else {
            for (j = 0; j < md; j++) {
                opa[j] = G->na[(4 * p + i) * md + j];
                opb[j] = G->nb[(4 * p + i) * md + j];
                opc[j] = G->nc[(4 * p + i) * md + j] + P->coulomb;
            }
        }
        /* the rows cycle through the md directions and the ncombo combinations: each value worked
           out once, then repeated (no integer divisions per row) */
        if (md == nr) { pua = opa; pub = opb; puc = opc; }
        else {
            for (j = 0, l = 0; j < nr; j++, l = l + 1 == md ? 0 : l + 1) { ua[j] = opa[l]; ub[j] = opb[l]; uc[j] = opc[l]; }
            pua = ua; pub = ub; puc = uc;
        }
        /* friction helping: the Coulomb ramp and the chords of sqrt, every combination a row */
        akc = np_max(ak, TINY_RATE);
        if (vec) {
            x1 = x1v[i];
            cb[0] = cb0v[i];
        } else {
            t = P->sign_rate3 / akc;
            x1 = t * t;
            cb[0] = P->sat_coulomb / x1;
        }
        cc[0] = 0.0 * x1;
        cb[1] = 0.0 * x1;            cc[1] = P->sat_coulomb + 0.0 * x1;
        if (P->has_x0) {
            vb[0] = inv_r0; vc[0] = 0.0 * r0;
            vb[1] = slope;  vc[1] = chord_c;
        } else {
            vb[0] = 0.0 * akc; vc[0] = 0.0 * akc;
        }
        for (l = 0; l < ncombo; l++) {  /* combination l: Coulomb bound l / nchord, chord l % nchord */
            long cl = nchord == 2 ? l >> 1 : l, vl = nchord == 2 ? l & 1 : 0;
            lbc[l] = cb[cl] + P->viscous * akc * vb[vl];
            lcc[l] = cc[cl] + P->viscous * akc * vc[vl];
        }
        if (vec && (nr & 3) == 0) {  /* (as vectors, for the vectors that read them: see above) */
            quad vb4 = ncombo == 4 ? (quad){lbc[0], lbc[1], lbc[2], lbc[3]} : (quad){lbc[0], lbc[1], lbc[0], lbc[1]};
            quad vc4 = ncombo == 4 ? (quad){lcc[0], lcc[1], lcc[2], lcc[3]} : (quad){lcc[0], lcc[1], lcc[0], lcc[1]};
            for (j = 0; j < nr; j += LANES) {
                __builtin_memcpy(lb + j, &vb4, sizeof vb4);
                __builtin_memcpy(lc + j, &vc4, sizeof vc4);
            }
        } else
            for (j = 0, l = 0; j < nr; j++, l = l + 1 == ncombo ? 0 : l + 1) { lb[j] = lbc[l]; lc[j] = lcc[l]; }
        for (s_i = 0; s_i < 2; s_i++) {
            side = s_i == 0 ? 1.0 : -1.0;
            w = (np_sign(k) * side > 0 || G->reversal[4 * p + i]) ? 1.0 : 0.0;
            if (vec && (nr & 3) == 0) {  /* four rows at a time: each lane the scalar operations below */
                q = side_rows_quads(P, nr, side * a, side * b, side * c, w, pua, pub, puc, lb, lc,
                                    P->has_power && G->live[4 * p + i] != 0, ak, g0, g1, z, A, B, C, q);
                continue;
            }
            if ((nr & 1) == 0) {  /* two rows at a time: each lane the scalar operations below */
                q = side_rows_pairs(P, nr, side * a, side * b, side * c, w, pua, pub, puc, lb, lc,
                                    P->has_power && G->live[4 * p + i] != 0, ak, g0, g1, z, A, B, C, q);
                continue;
            }
            for (j = 0; j < nr; j++) {
                fa[j] = side * a + w * pua[j] - (1 - w) * 0.0;
                fb[j] = side * b + w * pub[j] - (1 - w) * lb[j];
                fc[j] = side * c + w * puc[j] - (1 - w) * lc[j];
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

static void point_rows_scalar(const row_params *P, const row_points *G, long p, double *A, double *B, double *C,
                              double z) {
    point_rows_impl(P, G, p, A, B, C, z, 0);
}

#if VECTOR_TARGET
ROWS_FN void point_rows_vector(const row_params *P, const row_points *G, long p, double *A, double *B, double *C,
                                 double z) {
    point_rows_impl(P, G, p, A, B, C, z, 1);
}
#endif

/* The rows of point p into A, B, C (r each), in vectors where the passes run in them (the same
   values bit for bit) */
static void point_rows(const row_params *P, const row_points *G, long p, double *A, double *B, double *C, double z) {
    if (vector_level < 0) topp_vectors(-1);
#if VECTOR_TARGET
    if (vector_level > 0) { point_rows_vector(P, G, p, A, B, C, z); return; }
#endif
    point_rows_scalar(P, G, p, A, B, C, z);
}

static void build_rows_plus(const row_params *P, const row_points *G, double *A, double *B, double *C, double z) {
    long p, r = P->r;
    for (p = 0; p < G->n; p++) point_rows(P, G, p, A + p * r, B + p * r, C + p * r, z);
}

/* All rows of G's points into (n, r) arrays. */
void build_rows(const row_params *P, const row_points *G, double *A, double *B, double *C) {
    build_rows_plus(P, G, A, B, C, -0.0);
}

#if VECTOR_TARGET
/* row_bounds' three minimums of one point's r rows in vectors; 0 (and nothing set) where a value
   is NaN or a minimum is zero: there the order of the rows decides (NaN's payload, the sign of
   zero), and the rows are taken one by one instead. */
ROWS_FN int bounds_vector(long r, const double *A, const double *B, const double *C, double *m0, double *m1,
                            double *m2) {
    quad M0 = QUAD(INFINITY), M1 = M0, M2 = M0, va, vb, vc, t;
    lquad nan = LQUAD(0);
    double out[3];
    long j, k;
    for (j = 0; j + LANES <= r; j += LANES) {
        __builtin_memcpy(&va, A + j, sizeof va);
        __builtin_memcpy(&vb, B + j, sizeof vb);
        __builtin_memcpy(&vc, C + j, sizeof vc);
        t = BLEND(vb > QUAD(0.0), -vc / vb, QUAD(INFINITY));
        nan |= t != t;
        M0 = BLEND(t < M0, t, M0);
        t = BLEND(va > QUAD(0.0), -vc / va, QUAD(INFINITY));
        nan |= t != t;
        M1 = BLEND(t < M1, t, M1);
        t = BLEND(va < QUAD(0.0), vc / va, QUAD(INFINITY));
        nan |= t != t;
        M2 = BLEND(t < M2, t, M2);
    }
    if (__builtin_ia32_movmskpd256((quad)nan)) return 0;
    out[0] = INFINITY; out[1] = INFINITY; out[2] = INFINITY;
    for (k = 0; k < LANES; k++) {
        if (M0[k] < out[0]) out[0] = M0[k];
        if (M1[k] < out[1]) out[1] = M1[k];
        if (M2[k] < out[2]) out[2] = M2[k];
    }
    for (; j < r; j++) {
        double t0 = B[j] > 0 ? -C[j] / B[j] : INFINITY, t1 = A[j] > 0 ? -C[j] / A[j] : INFINITY;
        double t2 = A[j] < 0 ? C[j] / A[j] : INFINITY;
        if (isnan(t0) || isnan(t1) || isnan(t2)) return 0;
        if (t0 < out[0]) out[0] = t0;
        if (t1 < out[1]) out[1] = t1;
        if (t2 < out[2]) out[2] = t2;
    }
    if (out[0] == 0 || out[1] == 0 || out[2] == 0) return 0;
    *m0 = out[0]; *m1 = out[1]; *m2 = out[2];
    return 1;
}
#endif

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
#if VECTOR_TARGET
        /* in vectors the minimum of values that are neither NaN nor zero (where the order of the
           rows does not matter); otherwise row by row */
        if (vector_level > 0 && bounds_vector(r, A, B, C, &m0, &m1, &m2)) {
            cap[p] = m0;
            u_up[p] = m1;
            u_dn[p] = m2;
            continue;
        }
#endif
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
    status = passes_normalised(n, r, s, rows, rows + n * r, rows + 2 * n * r, left_index, rows + 3 * n * r,
                               rows + 3 * n * r + nl * r, rows + 3 * n * r + 2 * nl * r, xbound, x_start, x_end, K,
                               xs);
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
        g1[i] = c1 / np_pow(r0, 3.0); /* (r0**3 in numpy: np.power's loop) */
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
INLINE void normal_rows_loop(long n, const double *N, const double *dirs,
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

#if VECTOR_TARGET
/* normal_rows_loop four directions at a time (m_dirs a multiple of four, at most MAX_DIRS): each
   lane the same fused multiply-adds in the same order, from the directions transposed to
   (4, 3, m_dirs) so that a vector loads four of one component */
__attribute__((target("avx2,fma"))) static void normal_rows_vector(long n, const double *N, const double *dirs,
                                                                    double mu, long m_dirs, double *out) {
    double by_component[4 * 3 * MAX_DIRS];
    long p, i, j, c;
    quad MU = QUAD(mu), y0, y1, y2, v;
    for (i = 0; i < 4; i++)
        for (j = 0; j < m_dirs; j++)
            for (c = 0; c < 3; c++) by_component[(i * 3 + c) * m_dirs + j] = dirs[(i * m_dirs + j) * 3 + c];
    for (p = 0; p < n; p++)
        for (i = 0; i < 4; i++) {
            const double *x = N + (4 * p + i) * 3, *y = by_component + i * 3 * m_dirs;
            quad x0 = QUAD(x[0]), x1 = QUAD(x[1]), x2 = QUAD(x[2]);
            for (j = 0; j < m_dirs; j += LANES) {
                __builtin_memcpy(&y0, y + j, sizeof y0);
                __builtin_memcpy(&y1, y + m_dirs + j, sizeof y1);
                __builtin_memcpy(&y2, y + 2 * m_dirs + j, sizeof y2);
                v = MU * __builtin_ia32_vfmaddpd256(x2, y2, __builtin_ia32_vfmaddpd256(x1, y1, x0 * y0));
                __builtin_memcpy(out + (4 * p + i) * m_dirs + j, &v, sizeof v);
            }
        }
}
#endif

void normal_rows(long n, const double *N, const double *dirs, double mu, long m_dirs, double *out) {
    if (vector_level < 0) topp_vectors(-1);
#if VECTOR_TARGET
    if (vector_level > 0 && (m_dirs & 3) == 0 && m_dirs <= MAX_DIRS && HAS_FUSED()) {
        normal_rows_vector(n, N, dirs, mu, m_dirs, out);
        return;
    }
#endif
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

/* ---- the grid (speedopt.timing.grid.make_grid) in three calls around the path's evaluation and
   numpy's arccos ---- */

/* a value in numpy's union1d terms: not NaN, not a negative zero (then sorted unique lists are
   one list whatever the order of equal values) */
static int plain_value(double v) { return v == v && !(v == 0.0 && signbit(v)); }

/* np.union1d of two sorted (non-decreasing) lists of plain values: their merge, equal values once;
   -1 if a list is out of order or holds a value that is not plain. */
static long merge_unique_sorted(const double *a, long na, const double *b, long nb, double *out) {
    long i, j, n = 0;
    for (i = 0; i < na; i++) if (!plain_value(a[i]) || (i && a[i] < a[i - 1])) return -1;
    for (i = 0; i < nb; i++) if (!plain_value(b[i]) || (i && b[i] < b[i - 1])) return -1;
    i = 0;
    j = 0;
    while (i < na || j < nb) {
        double v = (j >= nb || (i < na && a[i] <= b[j])) ? a[i++] : b[j++];
        if (n == 0 || v != out[n - 1]) out[n++] = v;
    }
    return n;
}

/* make_grid's first points: np.linspace(0.0, length, m) (m >= 2: i * step + 0.0, the end set to
   length) and np.clip(bp, 0.0, length) (nbp values; clipped is scratch), their union into out
   (m + nbp values at most).  Returns the count, or -1 where numpy's way must be taken (a step of
   zero, which linspace treats apart; values NaN or out of order). */
long grid_start(long m, double length, const double *bp, long nbp, double *lin, double *clipped, double *out) {
    long i;
    double step = length / (double)(m - 1), v;
    if (!(step != 0.0) || !isfinite(step) || !isfinite(length)) return -1;
    for (i = 0; i < m; i++) lin[i] = (double)i * step + 0.0;
    lin[m - 1] = length;
    for (i = 0; i < nbp; i++) {  /* numpy's clip of a float: max then min, NaN kept */
        v = bp[i];
        v = isnan(v) ? v : (v > 0.0 ? v : 0.0);
        clipped[i] = isnan(v) ? v : (v < length ? v : length);
    }
    return merge_unique_sorted(lin, m, clipped, nbp, out);
}

/* refine_by_turning before its arccos: the clipped dot products (n - 1) of neighbouring unit tip
   directions d (n, 4; x, y, z used), row_sums' order (0.0, then x, y, z), and flat[k] = 1 where a
   neighbour has no direction (the tip does not turn there; numpy's masked division).  Returns 0,
   or -1 where a direction is not finite (numpy's way then). */
long grid_turn_dots(long n, const double *d, double *unit, double *dots, unsigned char *flat) {
    long i, k;
    int c;
    for (i = 0; i < n; i++) {
        const double *r = d + i * 4;
        double norm = sqrt(((0.0 + r[0] * r[0]) + r[1] * r[1]) + r[2] * r[2]);
        if (!isfinite(norm)) return -1;
        for (c = 0; c < 3; c++) unit[i * 4 + c] = norm > 0 ? r[c] / norm : 0.0;
        unit[i * 4 + 3] = norm;
    }
    for (k = 0; k + 1 < n; k++) {
        const double *a = unit + (k + 1) * 4, *b = unit + k * 4;
        dots[k] = np_clip(((0.0 + a[0] * b[0]) + a[1] * b[1]) + a[2] * b[2], -1.0, 1.0);
        flat[k] = (a[3] == 0 || b[3] == 0) ? 1 : 0;
    }
    return 0;
}

/* The rest of make_grid from turn = arccos(dots) (n - 1) and flat: the points refine_by_turning
   adds inside each interval turning by more than max_turn, merged with s (n, sorted unique), then
   the points closer than resolution to the one before them (or to the end) dropped, the end added
   (and the midpoint where only the two ends remain).  extra: room for cap points; out: for
   n + cap + 3.  Returns the count, -2 where more than cap points are added, or -1 where numpy's
   way must be taken (a turn NaN or too large, the points out of order). */
long grid_finish(long n, const double *s, const double *turn, const unsigned char *flat, double max_turn,
                 double length, double resolution, long cap, double *extra, double *out) {
    long k, step, e, ne = 0, m, i, kept = 0;
    double q, lo, span, end = length - resolution;
    for (k = 0; k + 1 < n; k++) {
        if (flat[k]) continue;
        q = ceil(turn[k] / max_turn);
        if (!(q == q) || q > 1e9) return -1;
        e = (long)q - 1;
        if (e <= 0) continue;
        if (ne + e > cap) return -2;  /* (the caller retries with room for every turn) */
        lo = s[k];
        span = s[k + 1] - s[k];
        for (step = 1; step <= e; step++) extra[ne++] = lo + ((double)step / (double)(e + 1)) * span;
    }
    if (ne) {
        m = merge_unique_sorted(s, n, extra, ne, out);
        if (m < 0) return -1;
    } else {
        for (i = 0; i < n; i++) out[i] = s[i];
        m = n;
    }
    /* keep[i]: s[i] - s[i - 1] > resolution (s[0] kept), and s[i] < length - resolution (in place:
       each test reads the unfiltered value before it, saved) */
    {
        double prev = out[0];
        for (i = 0; i < m; i++) {
            double v = out[i];
            int keep = (i == 0 || v - prev > resolution) && v < end;
            prev = v;
            if (keep) out[kept++] = v;
        }
    }
    if (kept == 0) { out[0] = 0.0; out[1] = length; kept = 2; }
    else out[kept++] = length;
    if (kept == 2) { out[0] = 0.0; out[1] = 0.5 * length; out[2] = length; kept = 3; }
    return kept;
}

/* ---- topp.topp_profile's solve at the estimate's tangent points, with what it does to x after ---- */

/* topp_estimate_passes (its left_index made here from redo, its work arrays allocated here), then
   what topp_profile does with the profile: x = (sqrt x)^2 as sd**2 gives it, 0 at the rest points
   (rest, nrest indices), then info[0] = the first point whose x is not finite (-1: none) and
   info[1] = the first grid interval whose two ends are still (x <= 0) and whose length is positive
   (topp._check_moves; -1: none).  x_out (n) is written only where the passes are done (status 0).
   The same status codes; -1 when out of memory. */
long topp_estimate_profile(const row_params *P0, const row_params *P1, const row_points *right,
                           const row_points *left, const long *redo, const double *s, const double *xbound,
                           double x_start, double x_end, const double *x_creep, const double *x_creep_left,
                           const long *rest, long nrest, double *x_out, long *info) {
    long n = right->n, nl = left->n, i, l, nw = nl > 0 ? nl : 1;
    double *work = malloc(sizeof(double) * (size_t)(6 * n + 3 * nw)), v;
    long *left_index = malloc(sizeof(long) * (size_t)(n > 0 ? n : 1));
    int status;
    if (work == NULL || left_index == NULL) { free(work); free(left_index); return -1; }
    for (i = 0; i < n; i++) left_index[i] = -1;
    for (l = 0; l < nl; l++) left_index[redo[l]] = l;
    for (i = 3 * n; i < 6 * n; i++) work[i] = 0.0;  /* K (2 n) and xs (n), as np.zeros */
    status = topp_estimate_passes(P0, P1, right, left, redo, s, left_index, xbound, x_start, x_end, x_creep,
                                  x_creep_left, work, work + n, work + 2 * n, work + 6 * n, work + 6 * n + nw,
                                  work + 6 * n + 2 * nw, work + 3 * n, work + 5 * n);
    free(left_index);
    info[0] = -1;
    info[1] = -1;
    if (status == 0) {
        for (i = 0; i < n; i++) {
            v = sqrt(work[5 * n + i]);
            x_out[i] = v * v;
        }
        for (l = 0; l < nrest; l++) x_out[rest[l]] = 0.0;
        for (i = 0; i < n; i++)
            if (!isfinite(x_out[i])) { info[0] = i; break; }
        if (info[0] < 0)
            for (i = 0; i + 1 < n; i++)
                if (x_out[i] <= 0.0 && x_out[i + 1] <= 0.0 && s[i + 1] - s[i] > 0) { info[1] = i; break; }
    }
    free(work);
    return status;
}

/* ---- topp_profile's set-up of a grid's solve (speedopt.timing.topp.topp_profile) ---- */

/* path_grid_sides' joins: the grid points s[i] (i >= 1; n points) within 1e-12 of a join (joins,
   nj sorted values, as numpy's searchsorted and the two neighbours give it) into jumps, and s with
   max(s[i] - left_eps, s[i - 1]) of each appended into both (n + jumps).  Returns the number of
   jumps, or -1 where numpy's way must be taken (NaN, joins out of order, a zero or an equal pair
   in the maximum, where numpy's choice of a signed zero would decide). */
long grid_sides(long n, const double *s, long nj, const double *joins, double left_eps, long *jumps,
                double *both) {
    long i, lo, hi, mid, k, m = 0;
    double v, g0, g1, gap, a, b;
    if (nj < 1) return -1;
    for (i = 0; i < nj; i++) if (joins[i] != joins[i] || (i && joins[i] < joins[i - 1])) return -1;
    for (i = 0; i < n; i++) {
        if (s[i] != s[i]) return -1;
        both[i] = s[i];
    }
    for (i = 1; i < n; i++) {
        v = s[i];
        lo = 0;
        hi = nj;  /* the first k with joins[k] >= v (searchsorted, side left) */
        while (lo < hi) {
            mid = lo + (hi - lo) / 2;
            if (joins[mid] < v) lo = mid + 1; else hi = mid;
        }
        k = lo;
        g0 = fabs(joins[k < nj - 1 ? k : nj - 1] - v);
        g1 = fabs(joins[k - 1 > 0 ? k - 1 : 0] - v);
        gap = g1 < g0 ? g1 : g0;  /* (neither is NaN) */
        if (gap <= 1e-12) jumps[m++] = i;
    }
    for (k = 0; k < m; k++) {
        i = jumps[k];
        a = s[i] - left_eps;
        b = s[i - 1];
        if (a == 0.0 || b == 0.0 || a == b) return -1;
        both[n + k] = a > b ? a : b;
    }
    return m;
}

/* topp_profile's bounds, reversal flags and power flags of a grid (n points) and of its left side
   at the joins jumps (nj; their rates the rows n .. of k_both (n + nj, 4)): xbound (n) as
   velocity_bound_rows of both sides (their minimum at the joins), xcap's (or NULL) and x_stop's
   (topp.X_STOP) at the stops at (nat); the reversal flags of the right rates (rev, n x 4) and of the left ones;
   redo (the jumps and the points whose flags differ, increasing) with the left flags there
   (rev_left, nredo x 4) and the rows of k_both holding their rates (rows); power_can_bind of both
   (live, live_left; has_power / has_force: whether the limits are set).  Returns nredo, -1
   where numpy's way must be taken (NaN rates or bounds), -2 when out of memory. */
long grid_setup(long n, long nj, const double *k_both, const long *jumps, long has_velocity, double velocity,
                double cap, const double *xcap, long nat, const long *at, double x_stop, long has_power, long has_force,
                double force, double power, double *xbound, unsigned char *rev, unsigned char *rev_left,
                long *redo, long *rows, unsigned char *live, unsigned char *live_left) {
    long i, j, c, p, nredo = 0, ntot = n + nj;
    double m, x, t;
    const double *kl;
    double *bound = malloc(sizeof(double) * (size_t)(ntot > 0 ? ntot : 1));
    long *jump_at = malloc(sizeof(long) * (size_t)(n > 0 ? n : 1));
    double sig_prev[4], sig[4];
    if (bound == NULL || jump_at == NULL) { free(bound); free(jump_at); return -2; }
    if (has_velocity && velocity != velocity) { free(bound); free(jump_at); return -1; }
    for (i = 0; i < ntot * 4; i++) if (k_both[i] != k_both[i]) { free(bound); free(jump_at); return -1; }
    for (i = 0; i < ntot; i++) {  /* velocity_bound_rows: (v / max |k|)^2, at most cap */
        if (!has_velocity) { bound[i] = cap; continue; }
        m = fabs(k_both[4 * i]);
        for (c = 1; c < 4; c++) m = fabs(k_both[4 * i + c]) > m ? fabs(k_both[4 * i + c]) : m;
        t = velocity / m;
        x = t * t;
        bound[i] = x < cap ? x : cap;  /* (x is not NaN: m is not) */
    }
    for (i = 0; i < n; i++) { xbound[i] = bound[i]; jump_at[i] = -1; }
    for (j = 0; j < nj; j++) {
        i = jumps[j];
        jump_at[i] = j;
        xbound[i] = bound[n + j] < xbound[i] ? bound[n + j] : xbound[i];
    }
    if (xcap != NULL)
        for (i = 0; i < n; i++) {
            if (xcap[i] != xcap[i]) { free(bound); free(jump_at); return -1; }
            xbound[i] = xcap[i] < xbound[i] ? xcap[i] : xbound[i];
        }
    if (x_stop != x_stop) { free(bound); free(jump_at); return -1; }
    for (j = 0; j < nat; j++) xbound[at[j]] = x_stop < xbound[at[j]] ? x_stop : xbound[at[j]];
    /* the reversal flags (topp._reversals) of the right rates, then of the left ones (the right
       ones but at the joins), and where they differ */
    for (p = 0; p < 2; p++) {
        unsigned char *out = p == 0 ? rev : rev_left;  /* (rev_left: n x 4 scratch first) */
        for (i = 0; i < n; i++) {
            const double *kk = p == 1 && jump_at[i] >= 0 ? k_both + 4 * (n + jump_at[i]) : k_both + 4 * i;
            for (c = 0; c < 4; c++) {
                sig[c] = kk[c] > 0 ? 1.0 : (kk[c] < 0 ? -1.0 : 0.0);
                out[4 * i + c] = fabs(kk[c]) < TINY_RATE;
                if (i > 0 && sig[c] * sig_prev[c] <= 0) { out[4 * i + c] = 1; out[4 * (i - 1) + c] = 1; }
                sig_prev[c] = sig[c];
            }
        }
    }
    for (i = 0; i < n; i++) {
        int differ = jump_at[i] >= 0;
        for (c = 0; c < 4 && !differ; c++) differ = rev[4 * i + c] != rev_left[4 * i + c];
        if (differ) {
            for (c = 0; c < 4; c++) rev_left[4 * nredo + c] = rev_left[4 * i + c];  /* (nredo <= i) */
            redo[nredo] = i;
            rows[nredo++] = jump_at[i] >= 0 ? n + jump_at[i] : i;
        }
    }
    /* power_can_bind: force |k| sqrt(max(xbound, 0)) > power */
    for (i = 0; i < n + nredo; i++) {
        int left_side = i >= n;
        long at_row = left_side ? rows[i - n] : i;
        unsigned char *out = left_side ? live_left + 4 * (i - n) : live + 4 * i;
        double xb = left_side ? xbound[redo[i - n]] : xbound[i], r;
        kl = k_both + 4 * at_row;
        r = sqrt(xb > 0.0 ? xb : 0.0);
        for (c = 0; c < 4; c++)
            out[c] = !has_power ? 0 : !has_force ? 1 : (force * fabs(kl[c])) * r > power;
    }
    free(bound);
    free(jump_at);
    return nredo;
}

/* topp_profile's rest points on a grid s (n sorted points) with no midpoints to add: the grid
   indices at (nstops) of the forced stops (topp._stop_indices: the nearer of the two neighbours
   searchsorted gives, the lower on a tie), then into rest (nstops + 2) at and the ends where their
   speed is 0 (start_rest, end_rest).  Returns the count of rest, or -1 where numpy's way must be
   taken: a stop NaN or farther than far from every grid point (numpy raises), or two rest points
   next to each other (topp.rest_midpoints adds a point between them). */
long grid_rests(long n, const double *s, long nstops, const double *stops, double far, long start_rest,
                long end_rest, long *at, long *rest) {
    long i, j, lo, hi, mid, k, nr = 0;
    unsigned char *flag;
    double v;
    if (n < 1) return -1;
    for (i = 0; i < n; i++) if (s[i] != s[i]) return -1;  /* (numpy sorts NaN last) */
    for (j = 0; j < nstops; j++) {
        v = stops[j];
        if (v != v) return -1;
        lo = 0;
        hi = n;  /* searchsorted, side left */
        while (lo < hi) {
            mid = lo + (hi - lo) / 2;
            if (s[mid] < v) lo = mid + 1; else hi = mid;
        }
        hi = lo < n - 1 ? lo : n - 1;
        lo = hi - 1 > 0 ? hi - 1 : 0;
        k = fabs(s[lo] - v) <= fabs(s[hi] - v) ? lo : hi;
        if (!(fabs(s[k] - v) <= far)) return -1;
        at[j] = k;
        rest[nr++] = k;
    }
    if (start_rest) rest[nr++] = 0;
    if (end_rest) rest[nr++] = n - 1;
    if (nr < 2) return nr;
    flag = calloc((size_t)n, 1);
    if (flag == NULL) return -1;
    for (i = 0; i < nr; i++) flag[rest[i]] = 1;
    for (i = 0; i + 1 < n; i++)
        if (flag[i] && flag[i + 1]) { free(flag); return -1; }
    free(flag);
    return nr;
}

/* ---- the reachability check's region test (speedopt.timing.statics._first_fault) ---- */

/* The first of n tips (x, y, z, theta rows) that Workspace.contains_tip rejects: not
   x^2 + y^2 <= r2_max, z_lo <= z <= z_hi and |theta| <= theta_max (the bounds as contains_tip
   works them out, its tolerance included; NaN fails), or -1 where all are inside. */
long first_outside(long n, const double *tips, double r2_max, double z_lo, double z_hi, double theta_max) {
    long i;
    for (i = 0; i < n; i++) {
        const double *t = tips + 4 * i;
        if (!((t[0] * t[0] + t[1] * t[1] <= r2_max) && (t[2] >= z_lo) && (t[2] <= z_hi) && (fabs(t[3]) <= theta_max)))
            return i;
    }
    return -1;
}

/* ---- a window's solve from its evaluated grid in one call (speedopt.timing.topp._window_profile) ---- */

/* What topp_window reads and writes: the evaluation of both sides of a grid (n points, then the
   left sides at the nj joins `jumps`: the rows n .. of each (n + nj, ...) array), grid_setup's
   arguments, the rest points, the row parameters (P1 with power rows where the limits have a
   power limit, P1 without them otherwise or where no power row can bind) and the outputs. */
typedef struct {
    long n, nj;
    const double *s, *a, *b, *c, *k, *k2, *normal_a, *normal_b, *normal_c;  /* (n + nj, 4) / (n + nj, 4, 3) */
    const long *jumps;
    long has_velocity;
    double velocity, cap;
    const double *xcap;  /* (n,) or NULL */
    long nat;
    const long *at;
    double x_stop;
    long has_power, has_force;
    double force, power;
    const long *rest;
    long nrest;
    const row_params *P0, *P1, *P1_power;
    double x_start, x_end;
    double *xbound;            /* (n,) out: grid_setup's */
    unsigned char *flags;      /* (16 n + 1) out: grid_setup's rev, rev_left, live, live_left */
    long *ints;                /* (2 n + 1) out: grid_setup's redo, rows */
    double *x_out;             /* (n,) out: the profile */
    long *info;                /* (2,) out: topp_estimate_profile's */
    long nredo;                /* out */
} window_call;

/* grid_setup on W's grid, the left sides' coefficients gathered from the rows grid_setup names
   (left_rows), then topp_estimate_profile on the right and left points with their polygon rows
   and creep bounds worked out here: what topp._solve_grid and topp._estimated_profile do for a
   window (estimate_start, one round) with the kernel making the polygon rows.  Returns
   topp_estimate_profile's status, -3 where grid_setup hands over to numpy (or is out of memory),
   -4 where exactly one point has a left side (its polygon rows are numpy's, which for one point
   may differ from the kernel's), -1 when out of memory. */
long topp_window(window_call *W) {
    long n = W->n, nredo, l, c, status;
    unsigned char *rev = W->flags, *rev_left = W->flags + 4 * n, *live = W->flags + 8 * n, *live_left = W->flags + 12 * n;
    long *redo = W->ints, *rows = W->ints + n;
    row_points R, L;
    double *gathered;
    int power;
    nredo = grid_setup(n, W->nj, W->k, W->jumps, W->has_velocity, W->velocity, W->cap, W->xcap, W->nat, W->at,
                       W->x_stop, W->has_power, W->has_force, W->force, W->power, W->xbound, rev, rev_left, redo,
                       rows, live, live_left);
    W->nredo = nredo;
    if (nredo < 0) return -3;
    if (nredo == 1) return -4;
    power = 0;
    if (W->has_power)
        for (l = 0; l < 4 * (n + nredo) && !power; l++) power = (l < 4 * n ? live[l] : live_left[l - 4 * n]) != 0;
    /* the left points' coefficients: rows `rows` of each array, and their bounds xbound[redo] */
    gathered = malloc(sizeof(double) * (size_t)(nredo > 0 ? nredo * (5 * 4 + 3 * 12 + 1) : 1));
    if (gathered == NULL) return -1;
    for (l = 0; l < nredo; l++) {
        long row = rows[l];
        for (c = 0; c < 4; c++) {
            gathered[(0 * nredo + l) * 4 + c] = W->a[4 * row + c];
            gathered[(1 * nredo + l) * 4 + c] = W->b[4 * row + c];
            gathered[(2 * nredo + l) * 4 + c] = W->c[4 * row + c];
            gathered[(3 * nredo + l) * 4 + c] = W->k[4 * row + c];
            gathered[(4 * nredo + l) * 4 + c] = W->k2[4 * row + c];
        }
        for (c = 0; c < 12; c++) {
            gathered[20 * nredo + l * 12 + c] = W->normal_a[12 * row + c];
            gathered[32 * nredo + l * 12 + c] = W->normal_b[12 * row + c];
            gathered[44 * nredo + l * 12 + c] = W->normal_c[12 * row + c];
        }
        gathered[56 * nredo + l] = W->xbound[redo[l]];
    }
    memset(&R, 0, sizeof R);
    memset(&L, 0, sizeof L);
    R.n = n; R.a = W->a; R.b = W->b; R.c = W->c; R.k = W->k; R.k2 = W->k2;
    R.reversal = rev; R.live = power ? live : NULL; R.xmax = W->xbound;
    R.normal_a = W->normal_a; R.normal_b = W->normal_b; R.normal_c = W->normal_c;
    L.n = nredo;
    if (nredo > 0) {
        L.a = gathered; L.b = gathered + 4 * nredo; L.c = gathered + 8 * nredo; L.k = gathered + 12 * nredo;
        L.k2 = gathered + 16 * nredo; L.reversal = rev_left; L.live = power ? live_left : NULL;
        L.xmax = gathered + 56 * nredo;
        L.normal_a = gathered + 20 * nredo; L.normal_b = gathered + 32 * nredo; L.normal_c = gathered + 44 * nredo;
    }
    status = topp_estimate_profile(W->P0, power ? W->P1_power : W->P1, &R, &L, nredo > 0 ? redo : NULL, W->s,
                                   W->xbound, W->x_start, W->x_end, NULL, NULL, W->nrest > 0 ? W->rest : NULL,
                                   W->nrest, W->x_out, W->info);
    free(gathered);
    return status;
}
