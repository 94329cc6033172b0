/* Tip paths of line/arc segments and the platform poses under them, for many s at once.
 *
 * The reference is numpy: SegmentPath.evaluate_orders, ConcatPath.evaluate_orders and
 * SubPath.evaluate_orders (speedopt/paths/) and pose_from_tip (speedopt/kinematics.py).  Every
 * value is computed with the same floating-point operations in the same order as there (numpy's
 * clip, searchsorted and minimum semantics, the products grouped as numpy broadcasts them), so
 * the results are bit-identical; cos and sin are libm's, used only after speedopt.path_kernel
 * checked once per process that they equal numpy's on this machine (trig_probe).  Compiled with
 * -ffp-contract=off and without -ffast-math.  Orders 0..2 only (order 3 stays with numpy).
 */
#include <math.h>
#include <stdint.h>
#include <stddef.h>
#include <string.h>

#define ROTATION_RADIUS 0.05
#define SNAP 1e-13

typedef struct {
    int64_t concat;        /* 0: one SegmentPath; 1: a ConcatPath of SegmentPaths on one table */
    int64_t nseg;
    const double *s0;      /* (nseg,) each segment's start (each part's own in a ConcatPath) */
    const double *seg_length;
    const double *c, *e1, *e2, *v; /* (nseg, 4) each */
    const double *r, *rr, *phi0, *omega;
    double length;         /* the path's length */
    int64_t nparts;        /* ConcatPath only from here */
    const double *offsets; /* nparts + 1 */
    const double *lengths; /* nparts */
    const int64_t *first;  /* nparts: each part's first row */
    const int64_t *count;  /* nparts: its number of rows */
    int64_t nsnap;
    const double *snap_s;
    const double *snap_local;
    const int64_t *snap_part;
} path_table;

/* numpy's clip of a float (umath.clip): NaN stays, max then min by > and <. */
static inline double clipd(double x, double lo, double hi) {
    double v = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(v) ? v : (v < hi ? v : hi);
}

static inline int64_t clipi(int64_t x, int64_t lo, int64_t hi) {
    int64_t v = x > lo ? x : lo;
    return v < hi ? v : hi;
}

/* searchsorted(a[0:n], v, side) on a sorted a without NaN: the first index whose element is
 * > v (right) or >= v (left). */
static inline int64_t search_right(const double *a, int64_t n, double v) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + ((hi - lo) >> 1);
        if (a[mid] <= v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

static inline int64_t search_left(const double *a, int64_t n, double v) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + ((hi - lo) >> 1);
        if (a[mid] < v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* The searches above started where the previous point's ended (s mostly increases along a call):
 * on a sorted array the answer is unique, so checking the guess and its successor first gives the
 * same index as the full search.  hint[]: the last answers, -1 before the first. */
typedef struct {
    int64_t part, snap, row;
} hints;

static inline int64_t near_right(const double *a, int64_t n, double v, int64_t *h) {
    int64_t g = *h;
    if (g >= 0 && g <= n) {
        if ((g == 0 || a[g - 1] <= v) && (g == n || a[g] > v)) return g;
        if (g < n && a[g] <= v && (g + 1 == n || a[g + 1] > v)) return *h = g + 1;
    }
    return *h = search_right(a, n, v);
}

static inline int64_t near_left(const double *a, int64_t n, double v, int64_t *h) {
    int64_t g = *h;
    if (g >= 0 && g <= n) {
        if ((g == 0 || a[g - 1] < v) && (g == n || a[g] >= v)) return g;
        if (g < n && a[g] < v && (g + 1 == n || a[g + 1] >= v)) return *h = g + 1;
    }
    return *h = search_left(a, n, v);
}

static inline double minimum(double a, double b) { /* np.minimum for numbers */
    return (a < b || isnan(a)) ? a : b;
}

/* The segment row and local arc length of path s (the path's own evaluate_orders). */
static void locate(const path_table *t, hints *h, double s, int64_t *row, double *sl) {
    const double *s0 = t->s0;
    s = clipd(s, 0.0, t->length);
    if (!t->concat) {
        int64_t i = clipi(near_right(s0, t->nseg, s, &h->row) - 1, 0, t->nseg - 1);
        *row = i;
        *sl = minimum(s - s0[i], t->seg_length[i]);
        return;
    }
    int64_t np_ = t->nparts, ng = t->nsnap;
    int64_t idx = clipi(near_right(t->offsets, np_ + 1, s, &h->part) - 1, 0, np_ - 1);
    double local = s - t->offsets[idx];
    const double *g = t->snap_s;
    int64_t j = clipi(near_left(g, ng, s, &h->snap), 1, ng - 1);
    int64_t jm = j - 1 < 0 ? j - 1 + ng : j - 1, jj = j < 0 ? j + ng : j;
    if (fabs(g[jm] - s) <= fabs(g[jj] - s)) jj = jm;
    if (fabs(g[jj] - s) <= SNAP) {
        idx = t->snap_part[jj];
        local = t->snap_local[jj];
    }
    local = clipd(local, 0.0, t->lengths[idx]);
    int64_t first = t->first[idx], cnt = t->count[idx];
    int64_t hint = h->row - first; /* (the last row: a guess inside this part, or a miss) */
    int64_t k = clipi(near_right(s0 + first, cnt, local, &hint) - 1, 0, cnt - 1);
    h->row = first + hint;
    int64_t i = first + k;
    *row = i;
    *sl = minimum(local - s0[i], t->seg_length[i]);
}

/* cos and sin of the last angle: the same angle again (every line's phi = 0, a platform angle
 * that stays) costs no libm call; per call of the kernel (ctypes calls may run in parallel). */
typedef struct {
    int filled;
    double x, c, s;
} trig_cache;

static inline void cos_sin(trig_cache *m, double x, double *c, double *s) {
    if (!(m->filled && memcmp(&m->x, &x, sizeof x) == 0)) { /* bitwise: -0 and 0 differ in sin */
        m->c = cos(x);
        m->s = sin(x);
        m->x = x;
        m->filled = 1;
    }
    *c = m->c;
    *s = m->s;
}

/* SegmentPath.evaluate_segments_orders at (row, sl) for orders 0, 1, 2 (out: NULL to skip). */
static void segment_point(trig_cache *m, const path_table *t, int64_t i, double sl, double *o0, double *o1,
                          double *o2) {
    const double *c0 = t->c + 4 * i, *e1 = t->e1 + 4 * i, *e2 = t->e2 + 4 * i, *v = t->v + 4 * i;
    double r0 = t->r[i], rr = t->rr[i], phi0 = t->phi0[i], w = t->omega[i];
    double phi = phi0 + w * sl;
    double cs, sn;
    cos_sin(m, phi, &cs, &sn);
    double r = r0 + rr * sl;
    double c[4], p[4];
    for (int k = 0; k < 4; k++) {
        c[k] = cs * e1[k] + sn * e2[k];
        p[k] = cs * e2[k] - sn * e1[k];
    }
    if (o0) {
        for (int k = 0; k < 4; k++) o0[k] = c0[k] + r * c[k] + v[k] * sl;
        o0[3] /= ROTATION_RADIUS;
    }
    if (o1) {
        double rw = r * w;
        for (int k = 0; k < 4; k++) o1[k] = rr * c[k] + rw * p[k] + v[k];
        o1[3] /= ROTATION_RADIUS;
    }
    if (o2) {
        double a = 2 * rr * w, b = r * w * w;
        for (int k = 0; k < 4; k++) o2[k] = a * p[k] - b * c[k];
        o2[3] /= ROTATION_RADIUS;
    }
}

static void path_point(trig_cache *m, hints *h, const path_table *t, double s, double *o0, double *o1,
                       double *o2) {
    int64_t i;
    double sl;
    locate(t, h, s, &i, &sl);
    segment_point(m, t, i, sl, o0, o1, o2);
}

/* The path (sub = 0) or its SubPath view [sub_s0, sub_s0 + sub_len] (sub = 1; ``inside``: where
 * the view's end derivatives are taken, ``derivatives``: whether they are asked for and the view
 * has a length) at n values s; out0..2 (n, 4) or NULL.  Returns 0, or -1 for a NaN s (nothing
 * trusted: the caller uses numpy). */
int path_evaluate(const path_table *t, int64_t n, const double *s, int64_t sub, double sub_s0, double sub_len,
                  double inside, int64_t derivatives, double *out0, double *out1, double *out2) {
    for (int64_t k = 0; k < n; k++)
        if (isnan(s[k])) return -1;
    trig_cache m = {0, 0.0, 0.0, 0.0};
    hints h = {-1, -1, -1};
    for (int64_t k = 0; k < n; k++) {
        double *o0 = out0 ? out0 + 4 * k : NULL, *o1 = out1 ? out1 + 4 * k : NULL, *o2 = out2 ? out2 + 4 * k : NULL;
        if (!sub) {
            path_point(&m, &h, t, s[k], o0, o1, o2);
            continue;
        }
        double x = clipd(s[k], 0.0, sub_len), at = sub_s0 + x;
        if (derivatives && x >= sub_len) {
            path_point(&m, &h, t, inside, NULL, o1, o2);
            if (o0) path_point(&m, &h, t, at, o0, NULL, NULL);
        } else {
            path_point(&m, &h, t, at, o0, o1, o2);
        }
    }
    return 0;
}

/* _rot_yz(theta, v, k) at one theta. */
static inline void rot_yz(trig_cache *m, double th, const double *v, int k, double *out) {
    double ang = th + (double)k * M_PI / 2;
    double cs, sn;
    cos_sin(m + k, ang, &cs, &sn);
    out[0] = k == 0 ? v[0] : 0.0;
    out[1] = cs * v[1] + (-sn) * v[2];
    out[2] = sn * v[1] + cs * v[2];
}

/* pose_from_tip for orders 0..norders-1 (norders 1..3): tips and poses (n, 4) each. */
void pose_from_tip(int64_t n, const double *nozzle, int64_t norders, const double *tip0, const double *tip1,
                   const double *tip2, double *pose0, double *pose1, double *pose2) {
    trig_cache m[3] = {{0, 0.0, 0.0, 0.0}, {0, 0.0, 0.0, 0.0}, {0, 0.0, 0.0, 0.0}};
    for (int64_t k = 0; k < n; k++) {
        const double *a = tip0 + 4 * k;
        double r0[3], r1[3], r2[3];
        double th = a[3];
        rot_yz(m, th, nozzle, 0, r0);
        double *p = pose0 + 4 * k;
        for (int j = 0; j < 3; j++) p[j] = a[j] - r0[j];
        p[3] = a[3];
        if (norders < 2) continue;
        const double *b = tip1 + 4 * k;
        double t1 = b[3];
        rot_yz(m, th, nozzle, 1, r1);
        p = pose1 + 4 * k;
        for (int j = 0; j < 3; j++) p[j] = b[j] - r1[j] * t1;
        p[3] = b[3];
        if (norders < 3) continue;
        const double *c = tip2 + 4 * k;
        double t2 = c[3], t1sq = t1 * t1;
        rot_yz(m, th, nozzle, 2, r2);
        p = pose2 + 4 * k;
        for (int j = 0; j < 3; j++) p[j] = c[j] - (r2[j] * t1sq + r1[j] * t2);
        p[3] = c[3];
    }
}

/* cos and sin as the evaluation above takes them, for the once-per-process check against numpy. */
void trig_probe(int64_t n, const double *x, double *c, double *s) {
    for (int64_t k = 0; k < n; k++) {
        double cs = cos(x[k]), sn = sin(x[k]);
        c[k] = cs;
        s[k] = sn;
    }
}

/* ConcatPath.segment_rows: the row of each (part, local s) in the stacked table (the part's own
 * searchsorted(s0, local, "right") - 1, clipped into the part).  Returns 0, or -1 for a NaN local
 * or a part out of range (the caller uses numpy). */
int segment_rows(const path_table *t, int64_t n, const int64_t *part, const double *local, int64_t *rows) {
    for (int64_t k = 0; k < n; k++)
        if (isnan(local[k]) || part[k] < 0 || part[k] >= t->nparts) return -1;
    int64_t hint = -1, last_part = -1;
    for (int64_t k = 0; k < n; k++) {
        int64_t p = part[k], first = t->first[p], cnt = t->count[p];
        if (p != last_part) hint = -1;
        last_part = p;
        rows[k] = first + clipi(near_right(t->s0 + first, cnt, local[k], &hint) - 1, 0, cnt - 1);
    }
    return 0;
}

static int sorted_numbers(const double *a, int64_t n) { /* no NaN, never decreasing */
    for (int64_t k = 0; k < n; k++)
        if (isnan(a[k]) || (k > 0 && !(a[k] >= a[k - 1]))) return 0;
    return 1;
}

/* Whether the searches of path_evaluate and segment_rows find numpy's indices on this table:
 * the arrays they search are sorted numbers (numpy's searchsorted has no unique answer
 * otherwise), each part's rows follow the previous part's, and every snap point names a part. */
int table_valid(const path_table *t) {
    if (t->nseg < 1) return 0;
    if (!t->concat) return sorted_numbers(t->s0, t->nseg);
    if (t->nparts < 1 || t->nsnap < 1 || !sorted_numbers(t->offsets, t->nparts + 1)
        || !sorted_numbers(t->snap_s, t->nsnap))
        return 0;
    int64_t next = 0;
    for (int64_t p = 0; p < t->nparts; p++) {
        if (t->first[p] != next || t->count[p] < 1 || !sorted_numbers(t->s0 + next, t->count[p])) return 0;
        next += t->count[p];
    }
    if (next != t->nseg) return 0;
    for (int64_t j = 0; j < t->nsnap; j++)
        if (t->snap_part[j] < 0 || t->snap_part[j] >= t->nparts) return 0;
    return 1;
}
