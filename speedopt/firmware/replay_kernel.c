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

   replay_fused: replay_samples, the poses, the drive states and replay_loads of a piece in one
   call, a block of samples at a time (the poses and the drive states by address: the path
   kernel's pose_from_tip and the drive Function's pairs code, the code the separate calls run).
*/

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* What the samples of one phase (n midpoints) of move k share, computed once per phase (the
   same operations on the same operands as per sample: the same values). */
typedef struct {
    double dt, v0, acc, d0, half_acc, mid_weight, dth, theta0, start[3], r[3], offset[3], tip_accel[4];
    long n;
} phase_setup;

static inline void setup_phase(phase_setup *s, double dt, double v0, double acc, double d0, long k, long n,
                               long start_width, const double *start, long axes_width, const double *axes_r,
                               const double *theta, const double *move_d, double off_x, double off_y, double off_z)
{
    const double *st = start + start_width * k, *r = axes_r + axes_width * k;
    s->dt = dt;
    s->v0 = v0;
    s->acc = acc;
    s->d0 = d0;
    s->n = n;
    s->half_acc = 0.5 * acc;
    s->mid_weight = dt / (double)n;
    s->theta0 = theta[2 * k];
    s->dth = (theta[2 * k + 1] - theta[2 * k]) / move_d[k];
    s->offset[0] = off_x;
    s->offset[1] = off_y;
    s->offset[2] = off_z;
    for (int c = 0; c < 3; c++) {
        s->start[c] = st[c];
        s->r[c] = r[c];
        s->tip_accel[c] = r[c] * acc * 1e-3;
    }
    s->tip_accel[3] = s->dth * acc;
}

/* Sample j of the phase s: its tip states (4 each) and its weight. */
static inline void phase_sample(const phase_setup *s, long j, double *p, double *v, double *a, double *weight)
{
    long n = s->n;
    int end = j == 0 || j == n + 1;
    double frac = j == 0 ? 0.0 : (j == n + 1 ? 1.0 : ((double)j - 0.5) / (double)n);
    *weight = end ? 0.0 : s->mid_weight;
    double tau = frac * s->dt;
    double dist = (s->d0 + s->v0 * tau) + s->half_acc * (tau * tau);
    double speed = s->v0 + s->acc * tau;
    for (int c = 0; c < 3; c++) {
        p[c] = (s->start[c] + s->r[c] * dist) * 1e-3 + s->offset[c];
        v[c] = s->r[c] * speed * 1e-3;
        a[c] = s->tip_accel[c];
    }
    p[3] = s->theta0 + s->dth * dist;
    v[3] = s->dth * speed;
    a[3] = s->tip_accel[3];
}

void replay_samples(long n_phases, const double *dt, const double *v0, const double *acc, const double *d0,
                    const long *move, const long *nmid, long start_width, const double *start, long axes_width,
                    const double *axes_r, const double *theta, const double *move_d, double off_x, double off_y,
                    double off_z, double *tip0, double *tip1, double *tip2, double *weight)
{
    long at = 0;
    phase_setup s;
    for (long i = 0; i < n_phases; i++) {
        setup_phase(&s, dt[i], v0[i], acc[i], d0[i], move[i], nmid[i], start_width, start, axes_width, axes_r, theta,
                    move_d, off_x, off_y, off_z);
        for (long j = 0; j < nmid[i] + 2; j++, at++)
            phase_sample(&s, j, tip0 + 4 * at, tip1 + 4 * at, tip2 + 4 * at, weight + at);
    }
}

/* two drives of a sample as one SSE2 vector (GCC's and Clang's vector extensions: lane by lane
   the scalar operations, so the same values) */
typedef double drives2 __attribute__((vector_size(16)));
typedef long long mask2 __attribute__((vector_size(16)));

static inline drives2 load2(const double *p)
{
    drives2 x;
    memcpy(&x, p, sizeof x);
    return x;
}

static inline drives2 abs2(drives2 x) /* fabs: the sign bit cleared */
{
    const long long magnitude = 0x7fffffffffffffffLL;
    return (drives2)((mask2)x & (mask2){magnitude, magnitude});
}

static inline drives2 max2(drives2 cur, drives2 v) /* np.maximum(cur, v): NaN propagates */
{
    mask2 keep = (cur >= v) | (cur != cur);
    return (drives2)(((mask2)cur & keep) | ((mask2)v & ~keep));
}

/* replay_plan's loads of samples first..first+n-1 of a piece (f, qd, qdd: (n, 4); weight: n):
   per limit (force, |f| |qd|, |qd|, |qdd|, in that order) the running column maxima (numpy's:
   NaN propagates; sample 0 of the piece sets them), and, for each limit k with has_limit[k], the
   weights of the samples where any drive is above bounds[k] appended to scratch + k * stride
   (count[k] of them so far).  One pass, the comparisons of replay_loads' numpy code. */
static void loads_accumulate(long n, long first, const double *f, const double *qd, const double *qdd,
                             const double *weight, const long *has_limit, const double *bounds, double *maxima,
                             long *count, double *scratch, long stride)
{
    drives2 m[4][2], bound[4];
    long kept[4];
    int limited[4];
    for (int k = 0; k < 4; k++) {
        m[k][0] = load2(maxima + 4 * k);
        m[k][1] = load2(maxima + 4 * k + 2);
        bound[k] = (drives2){bounds[k], bounds[k]};
        kept[k] = count[k];
        limited[k] = has_limit[k] != 0;
    }
    if (first == 0 && n > 0) /* sample 0 sets the maxima (the maximum of it and itself is itself, to the bit) */
        for (int h = 0; h < 2; h++) {
            drives2 af = abs2(load2(f + 2 * h)), av = abs2(load2(qd + 2 * h)), aa = abs2(load2(qdd + 2 * h));
            m[0][h] = af;
            m[1][h] = af * av;
            m[2][h] = av;
            m[3][h] = aa;
        }
    for (long i = 0; i < n; i++) {
        mask2 over[4] = {{0, 0}, {0, 0}, {0, 0}, {0, 0}};
        for (int h = 0; h < 2; h++) {
            long at = 4 * i + 2 * h;
            drives2 af = abs2(load2(f + at)), av = abs2(load2(qd + at)), aa = abs2(load2(qdd + at));
            drives2 v[4] = {af, af * av, av, aa};
            for (int k = 0; k < 4; k++) {
                m[k][h] = max2(m[k][h], v[k]);
                over[k] |= v[k] > bound[k];
            }
        }
        for (int k = 0; k < 4; k++)
            if (limited[k] && (over[k][0] | over[k][1]))
                scratch[k * stride + kept[k]++] = weight[i];
    }
    for (int k = 0; k < 4; k++) {
        memcpy(maxima + 4 * k, &m[k][0], sizeof m[k][0]);
        memcpy(maxima + 4 * k + 2, &m[k][1], sizeof m[k][1]);
        count[k] = kept[k];
    }
}

/* The sums (ndarray.sum's) of the weights loads_accumulate kept: sums[k] is left alone where
   count[k] is 0. */
static void loads_sums(const long *count, const double *scratch, long stride, double *sums)
{
    for (int k = 0; k < 4; k++)
        if (count[k])
            sums[k] = 0.0 + np_pairwise_sum(scratch + k * stride, count[k]);
}

/* replay_plan's loads of one piece of n samples (f, qd, qdd: (n, 4)): per limit the column
   maxima in maxima (4 x 4), and, for each limit k with has_limit[k], the sum of the weights of
   the samples where any drive is above bounds[k] (count[k] of them; sums[k] is left alone where
   none is).  scratch: 4 n doubles. */
void replay_loads(long n, const double *f, const double *qd, const double *qdd, const double *weight,
                  const long *has_limit, const double *bounds, double *maxima, double *sums, long *count,
                  double *scratch)
{
    for (int k = 0; k < 16; k++)
        maxima[k] = 0.0;
    for (int k = 0; k < 4; k++)
        count[k] = 0;
    loads_accumulate(n, 0, f, qd, qdd, weight, has_limit, bounds, maxima, count, scratch, n);
    loads_sums(count, scratch, n, sums);
}

typedef void (*pose_fn)(int64_t n, const double *nozzle, int64_t norders, const double *tip0, const double *tip1,
                        const double *tip2, double *pose0, double *pose1, double *pose2);
typedef int (*pairs_fn)(int64_t n, const double *const *in, const int64_t *in_width, double *const *out,
                        const int64_t *out_width);

#define FUSED_BLOCK 256 /* samples per block: the block's states stay in the cache */

/* A block's states through the poses (the path kernel's pose_from_tip), the drive states (the
   pairs code of the drive Function: outputs io[0..nout) wide, f, qd, qdd at io[nout..nout+3))
   and into the loads.  work: 24 B + 4 nout B doubles.  Returns the pairs code's status. */
static int fused_block(long b, long first, double *work, const double *weight, pose_fn pose, const double *nozzle,
                       pairs_fn pairs, long nout, const int64_t *io, const long *has_limit, const double *bounds,
                       double *maxima, long *count, double *scratch, long stride)
{
    double *tip = work, *pos = work + 12 * FUSED_BLOCK, *out = work + 24 * FUSED_BLOCK;
    pose(b, nozzle, 3, tip, tip + 4 * FUSED_BLOCK, tip + 8 * FUSED_BLOCK, pos, pos + 4 * FUSED_BLOCK,
         pos + 8 * FUSED_BLOCK);
    const double *in[3] = {pos, pos + 4 * FUSED_BLOCK, pos + 8 * FUSED_BLOCK};
    const int64_t in_width[3] = {4, 4, 4};
    double *outs[16];
    for (long j = 0; j < nout; j++)
        outs[j] = out + 4 * FUSED_BLOCK * j;
    int status = pairs(b, in, in_width, outs, io);
    if (status)
        return status;
    loads_accumulate(b, first, outs[io[nout]], outs[io[nout + 1]], outs[io[nout + 2]], weight, has_limit, bounds,
                     maxima, count, scratch, stride);
    return 0;
}

/* replay_samples, pose_from_tip, the drive states and replay_loads of one piece of phases in one
   call, FUSED_BLOCK samples at a time (no array of the piece's states): the same operations in
   the same order on each sample, so the same maxima, counts and sums (nout <= 16, each output 4
   wide).  weight: the piece's n samples' weights (written); scratch: 4 n doubles; work: as
   fused_block's.  Returns 0, or the pairs code's status. */
int replay_fused(long n_phases, const double *dt, const double *v0, const double *acc, const double *d0,
                 const long *move, const long *nmid, long start_width, const double *start, long axes_width,
                 const double *axes_r, const double *theta, const double *move_d, double off_x, double off_y,
                 double off_z, const void *pose_address, const double *nozzle, const void *pairs_address, long nout,
                 const int64_t *io, const long *has_limit, const double *bounds, long n, double *weight,
                 double *maxima, double *sums, long *count, double *scratch, double *work)
{
    pose_fn pose = (pose_fn)pose_address;
    pairs_fn pairs = (pairs_fn)pairs_address;
    double *tip0 = work, *tip1 = work + 4 * FUSED_BLOCK, *tip2 = work + 8 * FUSED_BLOCK;
    long at = 0, in_block = 0;
    for (int k = 0; k < 16; k++)
        maxima[k] = 0.0;
    for (int k = 0; k < 4; k++)
        count[k] = 0;
    phase_setup s;
    for (long i = 0; i < n_phases; i++) {
        setup_phase(&s, dt[i], v0[i], acc[i], d0[i], move[i], nmid[i], start_width, start, axes_width, axes_r, theta,
                    move_d, off_x, off_y, off_z);
        for (long j = 0; j < nmid[i] + 2; j++) {
            phase_sample(&s, j, tip0 + 4 * in_block, tip1 + 4 * in_block, tip2 + 4 * in_block, weight + at);
            at++;
            if (++in_block == FUSED_BLOCK) {
                int status = fused_block(in_block, at - in_block, work, weight + at - in_block, pose, nozzle, pairs,
                                         nout, io, has_limit, bounds, maxima, count, scratch, n);
                if (status)
                    return status;
                in_block = 0;
            }
        }
    }
    if (in_block) {
        int status = fused_block(in_block, at - in_block, work, weight + at - in_block, pose, nozzle, pairs, nout,
                                 io, has_limit, bounds, maxima, count, scratch, n);
        if (status)
            return status;
    }
    loads_sums(count, scratch, n, sums);
    return 0;
}

/* scan_moves: the planner's rows of the lines in buf[pos:len) (whole lines, "\n" ends each;
   speedopt.firmware.klipper._MoveRows.add_lines' reading of speedopt's own output), the same
   steps as the reader (speedopt.gcode.reader.parse_gcode) and moves_from_items for three kinds of
   line: a comment or empty line (nothing), a bare "M204 S<digits>" (its S > 0 is the toolhead's
   acceleration), a bare "G92 E<number>" (the reader's E renamed) and a G0/G1 of the reader's _LINEAR_MOVE form (X Y Z E F in that order, each of
   at most six integer digits) when the reader is in mm and absolute XYZ.  Any other line (and
   line 1, a NUL byte, a negative F, a number too long to copy) stops the scan there: the caller
   reads it with the reader itself and calls again after it.

   st (doubles): 0-2 the reader's position (mm, file coordinates), 3 its E, 4 its F (when
   flag 0), 5-7 its G92 origin (mm), 8 the moves' A (rad), 9-11 the last end (m, when flag 1),
   12 the planner's E, 13-15 where the toolhead is (mm), 16 the toolhead's accel, 17 its max
   velocity, 18 the default F (mm/min).
   flags: 0 F known, 1 last end known (the reader's pos_m), 2 it is the planner's last end,
   3 the toolhead's place known, 4 stop before the next row, 5 E relative (M83), 6 the reader in
   mm and absolute XYZ, 7 moves read (set here), 8 in: the next line's number, out: the number
   of the line the scan stopped at.
   rows: ROW_WIDTH (17) doubles each, rows[*n_rows...cap) free; columns 13 and 14 (junction
   deviation, smoothing accel) are left for the caller.  Returns the offset the scan stopped at
   (len at the end, or where the rows are full); *reason is 0 at the end, 1 at a line for the
   reader, 2 with the rows full. */

#define SCAN_ROW 17

/* A number of _LINEAR_MOVE at p ([-+]?(\d{1,6}(\.\d*)?|\.\d+), then a blank or the end): its
   end, or NULL. */
static const char *scan_number6(const char *p, const char *end)
{
    if (p < end && (*p == '-' || *p == '+'))
        p++;
    if (p < end && *p >= '0' && *p <= '9') {
        int digits = 0;
        while (p < end && *p >= '0' && *p <= '9' && digits < 6) {
            p++;
            digits++;
        }
        if (p < end && *p == '.') {
            p++;
            while (p < end && *p >= '0' && *p <= '9')
                p++;
        }
    } else if (p < end && *p == '.') {
        p++;
        if (!(p < end && *p >= '0' && *p <= '9'))
            return NULL;
        while (p < end && *p >= '0' && *p <= '9')
            p++;
    } else {
        return NULL;
    }
    if (p < end && *p != ' ' && *p != '\t')
        return NULL;
    return p;
}

/* powers of ten exact as doubles (10^22 is the last) */
static const double exact_tens[16] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13,
                                      1e14, 1e15};

/* [-+]?digits[.digits] of at most 15 digits in [p, q) as m / 10^k, both exact doubles (m < 2^53):
   one division, rounded correctly, is the correctly rounded value strtod and float() give
   (Clinger's fast path).  0 for any other text (strtod reads it). */
static int short_decimal(const char *p, const char *q, double *out)
{
    int negative = 0, digits = 0, fraction = -1;
    uint64_t m = 0;
    if (p < q && (*p == '-' || *p == '+'))
        negative = *p++ == '-';
    for (; p < q; p++) {
        if (*p >= '0' && *p <= '9') {
            m = 10 * m + (uint64_t)(*p - '0');
            digits++;
            if (fraction >= 0)
                fraction++;
        } else if (*p == '.' && fraction < 0) {
            fraction = 0;
        } else {
            return 0;
        }
    }
    if (digits == 0 || digits > 15)
        return 0;
    double v = (double)m / exact_tens[fraction > 0 ? fraction : 0];
    *out = negative ? -v : v;
    return 1;
}

/* The number in [p, q) as Python's float() reads it (both round correctly); 0 if it cannot be
   copied or strtod reads other than all of it. */
static int scan_value(const char *p, const char *q, double *out)
{
    if (short_decimal(p, q, out))
        return 1;
    char text[64];
    long n = q - p;
    char *stop;
    if (n <= 0 || n >= (long)sizeof text)
        return 0;
    memcpy(text, p, n);
    text[n] = 0;
    *out = strtod(text, &stop);
    return stop == text + n;
}

/* scan_value of n texts of buf, text i at [starts[i], ends[i]): its value and whether it reads (for the tests). */
void scan_value_probe(const char *buf, long n, const long *starts, const long *ends, double *values, long *ok)
{
    for (long i = 0; i < n; i++)
        ok[i] = scan_value(buf + starts[i], buf + ends[i], values + i);
}

static int is_blank(char c) { return c == ' ' || c == '\t'; }

long scan_moves(const char *buf, long pos, long len, double *st, long *flags, double *rows, long *n_rows,
                long cap, long *reason)
{
    static const char letters[] = "XYZEF";
    long number = flags[8], k = *n_rows;
    *reason = 0;
    while (pos < len) {
        if (k >= cap) { /* (before the line: the caller makes room and calls again from it) */
            *reason = 2;
            flags[8] = number;
            *n_rows = k;
            return pos;
        }
        const char *line = buf + pos;
        const char *nl = memchr(line, '\n', len - pos);
        const char *text_end = nl ? nl : buf + len;
        long next = nl ? (nl - buf) + 1 : len;
        while (text_end > line && (text_end[-1] == '\r' || text_end[-1] == '\n'))
            text_end--;
        if (number == 1 || memchr(line, 0, text_end - line))
            goto reader;
        const char *code_end = memchr(line, ';', text_end - line);
        if (!code_end)
            code_end = text_end;
        if (code_end == line)
            goto done; /* a comment or an empty line */
        if (code_end - line > 6 && memcmp(line, "M204 S", 6) == 0) {
            const char *p = line + 6, *q = p;
            while (q < code_end && *q >= '0' && *q <= '9')
                q++;
            const char *digits_end = q;
            while (q < code_end && is_blank(*q))
                q++;
            double v;
            if (digits_end == p || q != code_end || !scan_value(p, digits_end, &v) || !(v > 0))
                goto reader;
            st[16] = v;
            goto done;
        }
        if (code_end - line > 5 && memcmp(line, "G92 E", 5) == 0) {
            /* the reader's _set_position of E alone (its number as _LINEAR_MOVE's, so within
               MAX_MAGNITUDE_MM); apply_command: G92 neither flushes nor changes the toolhead */
            const char *q = scan_number6(line + 5, code_end);
            double v;
            if (!q || !flags[6] || !scan_value(line + 5, q, &v))
                goto reader;
            while (q < code_end && is_blank(*q))
                q++;
            if (q != code_end)
                goto reader;
            st[3] = v;
            flags[1] = flags[2] = 0; /* the next move starts from the position, not from the last end */
            goto done;
        }
        {
            const char *p = line;
            while (p < code_end && is_blank(*p))
                p++;
            if (!(code_end - p >= 2 && p[0] == 'G' && (p[1] == '0' || p[1] == '1')))
                goto reader;
            p += 2;
            const char *word[5] = {0, 0, 0, 0, 0}, *word_end[5];
            int next_letter = 0;
            for (;;) {
                const char *q = p;
                while (q < code_end && is_blank(*q))
                    q++;
                if (q == code_end)
                    break;
                if (q == p)
                    goto reader; /* a word must follow a blank */
                int i = next_letter;
                while (i < 5 && letters[i] != *q)
                    i++;
                if (i == 5)
                    goto reader;
                const char *e = scan_number6(q + 1, code_end);
                if (!e)
                    goto reader;
                word[i] = q + 1;
                word_end[i] = e;
                next_letter = i + 1;
                p = e;
            }
            if (!flags[6])
                goto reader;
            double value[5];
            for (int i = 0; i < 5; i++)
                if (word[i] && !scan_value(word[i], word_end[i], &value[i]))
                    goto reader;
            if (word[4] && value[4] < 0)
                goto reader; /* the reader says what is wrong */
            if (word[4] && value[4] > 0) {
                st[4] = value[4];
                flags[0] = 1;
            }
            /* the reader's step (parse_gcode's _LINEAR_MOVE branch, in mm and absolute XYZ) */
            double x0 = st[0], y0 = st[1], z0 = st[2];
            double x1 = word[0] ? 0.0 + value[0] : x0;
            double y1 = word[1] ? 0.0 + value[1] : y0;
            double z1 = word[2] ? 0.0 + value[2] : z0;
            double e_delta = 0.0;
            if (word[3]) {
                if (flags[5]) {
                    e_delta = value[3];
                    st[3] = st[3] + value[3];
                } else {
                    e_delta = value[3] - st[3];
                    st[3] = value[3];
                }
            }
            double sx, sy, sz;
            if (flags[1]) {
                sx = st[9];
                sy = st[10];
                sz = st[11];
            } else {
                sx = (x0 + st[5]) * 1e-3;
                sy = (y0 + st[6]) * 1e-3;
                sz = (z0 + st[7]) * 1e-3;
            }
            double end_x = (x1 + st[5]) * 1e-3, end_y = (y1 + st[6]) * 1e-3, end_z = (z1 + st[7]) * 1e-3;
            st[0] = x1;
            st[1] = y1;
            st[2] = z1;
            st[9] = end_x;
            st[10] = end_y;
            st[11] = end_z;
            /* moves_from_items' step for a straight move */
            if (!flags[2] || !flags[3]) {
                sx = sx * 1e3;
                sy = sy * 1e3;
                sz = sz * 1e3;
                if (!flags[3] || fabs(st[13] - sx) > 1e-9 || fabs(st[14] - sy) > 1e-9 || fabs(st[15] - sz) > 1e-9) {
                    st[13] = sx;
                    st[14] = sy;
                    st[15] = sz;
                    flags[3] = 1;
                }
            }
            flags[1] = flags[2] = flags[7] = 1;
            double speed = (flags[0] ? st[4] : st[18]) / 60.0;
            double ex = end_x * 1e3, ey = end_y * 1e3, ez = end_z * 1e3;
            double e1 = st[12] + e_delta;
            if (ex == st[13] && ey == st[14] && ez == st[15] && e1 == st[12])
                goto done; /* F-only: no motion */
            double *row = rows + SCAN_ROW * k++;
            row[0] = st[13];
            row[1] = st[14];
            row[2] = st[15];
            row[3] = st[12];
            row[4] = ex;
            row[5] = ey;
            row[6] = ez;
            row[7] = e1;
            row[8] = st[8];
            row[9] = st[8];
            row[10] = speed;
            row[11] = st[17];
            row[12] = st[16];
            row[13] = 0.0;
            row[14] = 0.0;
            row[15] = flags[4] ? 1.0 : 0.0;
            row[16] = (double)number;
            st[13] = ex;
            st[14] = ey;
            st[15] = ez;
            st[12] = e1;
            flags[4] = 0;
        }
    done:
        pos = next;
        number++;
        continue;
    reader:
        *reason = 1;
        flags[8] = number;
        *n_rows = k;
        return pos;
    }
    flags[8] = number;
    *n_rows = k;
    return pos;
}
