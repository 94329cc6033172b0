/* The re-timed writer's commonest items in one pass (writer.py, RetimedWriter.batch_lines):
 * passed-through lines copied, moves written as polylines in absolute XYZ without an A word
 * (RetimedWriter._polyline_xyz, the reference: the same lines by the same steps) and absolute
 * moves written as they are (RetimedWriter.item_lines without pieces: the default M204 S back,
 * an F added where the printer's modal F is another).
 *
 * Numbers are printed by an exact fixed-point conversion (fmt_fixed; printf's "%.*f" for very
 * large ones) and words read by strtod: correctly rounded (exact decimal conversions, ties to
 * even), as Python's format(x, ".3f") and float(text) are, so the texts are Python's.
 * Non-finite values (printed differently) are declined: the item is then written by Python.  A move's line is read as the reader's plain move (plain_move.c: the words
 * _words gives it; another line is declined), its X Y Z E words kept as written.
 *
 * write_items(start, end, ...) writes items start.. until one it does not write (kind 2, or
 * declined, or the output buffer is full): it returns that item's index (end when all are
 * written) and why it stopped in *stop.  The writer's state (modal F, M204 S, relative E not
 * written yet, the X Y Z texts last written) is read from and written back to `state` and `pos`.
 * An item is written whole or not at all: its state is committed only once its lines fit.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define ITEM_LINE 0      /* a line written as it is */
#define ITEM_POLYLINE 1  /* a move with polyline points, absolute XYZ */
#define ITEM_VERBATIM 3  /* a move without pieces, absolute XYZ, in mm */
#define STOP_END 0
#define STOP_ITEM 1      /* an item of another kind: Python writes it */
#define STOP_DECLINED 2  /* an item this code does not write (non-finite values, another line form) */
#define STOP_FULL 3      /* the output buffer is full */
#define POS_SLOT 512     /* bytes of each X/Y/Z text slot (any text made here fits) */
#define POS_NONE (-1)    /* pos_len: no text (None) */
#define POS_OTHER (-2)   /* pos_len: a text this code never writes (Python keeps it) */
#define WORD_MAX 63      /* longest word text read here */
#define NUM_MAX 400      /* a double printed with %.5f fits */

static const double POWER10[6] = {1.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0};

/* format(v, f".{decimals}f") without a "-0.000" (writer._fmt), decimals <= 5, and in *value the
 * float of that text; its length.  |v| < 2**53 / 10**decimals: v * 10**decimals is rounded to an
 * integer exactly (v = m 2**e, m < 2**53: m 10**decimals 2**e in 128-bit integers, ties to even,
 * as the correctly rounded printf and Python do), and the text's float is that integer over
 * 10**decimals, one correctly rounded division (both exact doubles), as strtod reads it.  Other
 * values by printf and strtod. */
static int fmt_fixed(char *buf, double v, int decimals, double *value) {
    double scale = POWER10[decimals];
    if (!(fabs(v) < 9007199254740992.0 / scale)) {
        int n = snprintf(buf, NUM_MAX, "%.*f", decimals, v);
        if (buf[0] == '-') {
            int zero = 1;
            for (int i = 1; i < n; i++)
                if (buf[i] != '0' && buf[i] != '.') { zero = 0; break; }
            if (zero) {
                memmove(buf, buf + 1, (size_t)n);
                n--;
            }
        }
        *value = strtod(buf, NULL);
        return n;
    }
    uint64_t bits;
    memcpy(&bits, &v, sizeof bits);
    int negative = (int)(bits >> 63), exponent = (int)((bits >> 52) & 0x7ff);
    uint64_t mantissa = bits & ((UINT64_C(1) << 52) - 1);
    if (exponent) mantissa |= UINT64_C(1) << 52;
    int shift = (exponent ? exponent : 1) - 1075;  /* v = mantissa 2**shift */
    unsigned __int128 scaled = (unsigned __int128)mantissa * (uint64_t)scale;
    uint64_t units;  /* round(|v| 10**decimals), ties to even */
    if (shift >= 0) {
        units = (uint64_t)(scaled << shift);  /* (|v| < 2**53 / 10**decimals: no overflow) */
    } else if (shift <= -120) {
        units = 0;  /* (|v| 10**decimals < 2**-50: far below a half) */
    } else {
        int right = -shift;
        unsigned __int128 whole = scaled >> right, rest = scaled - (whole << right);
        unsigned __int128 half = (unsigned __int128)1 << (right - 1);
        units = (uint64_t)whole;
        if (rest > half || (rest == half && (units & 1))) units++;
    }
    char digits[24];
    int nd = 0;
    uint64_t u = units;
    do {
        digits[nd++] = (char)('0' + u % 10);
        u /= 10;
    } while (u);
    while (nd <= decimals) digits[nd++] = '0';  /* at least one digit before the point */
    int n = 0;
    if (negative && units) buf[n++] = '-';  /* ("-0.000" is written "0.000") */
    for (int i = nd - 1; i >= decimals; i--) buf[n++] = digits[i];
    if (decimals) {
        buf[n++] = '.';
        for (int i = decimals - 1; i >= 0; i--) buf[n++] = digits[i];
    }
    buf[n] = 0;
    double magnitude = (double)units / scale;
    *value = negative && units ? -magnitude : magnitude;
    return n;
}

/* float(word) of a word of at most WORD_MAX bytes. */
static double word_value(const char *word, long len) {
    char text[WORD_MAX + 1];
    memcpy(text, word, (size_t)len);
    text[len] = 0;
    return strtod(text, NULL);
}

typedef struct {
    char *out;
    long cap, len;
} Out;

static int put(Out *o, const char *s, long n) {
    if (o->len + n > o->cap) return 0;
    memcpy(o->out + o->len, s, (size_t)n);
    o->len += n;
    return 1;
}

static int same_text(const char *a, long a_len, const char *b, long b_len) {
    return a_len == b_len && memcmp(a, b, (size_t)a_len) == 0;
}

/* One polyline item; STOP_END when written (state committed), else why not. */
/* state: [0] modal F, [1] F known, [2] M204 S written last, [3] that known, [4] relative E not
 * written yet, [5] the default M204 S, [6] that given, [7] set to 1 where a move reset the
 * written positions (A's too, which Python keeps). */
static int polyline(const char *text, long text_len, const double *points, long n_points, const double *move,
                    double *state, char *pos, int64_t *pos_len, Out *o) {
    const char *semicolon = memchr(text, ';', (size_t)text_len);
    const char *code_end = semicolon ? semicolon : text + text_len;
    const char *word[5];
    long word_len[5];
    int g1 = 0;
    if (!plain_words(text, code_end, &g1, word, word_len)) return STOP_DECLINED;
    for (int a = 0; a < 4; a++)
        if (word_len[a] > WORD_MAX) return STOP_DECLINED;
    for (long n = 0; n < n_points; n++) {  /* (the values printed must be finite: Python prints nan, inf) */
        const double *p = points + 7 * n;
        if (!isfinite(p[0]) || !isfinite(p[1]) || !isfinite(p[2]) || !isfinite(p[3]) || !isfinite(p[6])
            || !(p[5] >= 0.1 && p[5] < INFINITY) || !(p[6] > 0.0))
            return STOP_DECLINED;  /* (F below 0.1: _fmt_feed's other decimals; M204 S0: its memo keeps a sign) */
    }
    double ox = move[0] * 1e3, oy = move[1] * 1e3, oz = move[2] * 1e3, e_delta = move[3];
    int relative_e = move[4] != 0.0;
    double feed_now = state[0], accel_now = state[2], e_carry = state[4];
    int feed_known = state[1] != 0.0, accel_known = state[3] != 0.0;
    int has_e = word_len[3] >= 0 || (relative_e && e_carry != 0.0);
    double e_start = 0.0;
    if (!relative_e) e_start = (word_len[3] >= 0 ? word_value(word[3], word_len[3]) : 0.0) - e_delta;
    double emitted = 0.0;
    /* the X Y Z texts last written: the slot's text, or pos_text (a text made here), per axis */
    char made[3][NUM_MAX];
    const char *pos_text[3];
    long pos_n[3];
    for (int a = 0; a < 3; a++) {
        pos_text[a] = pos + a * POS_SLOT;
        pos_n[a] = pos_len[a];
    }
    int tail = semicolon != NULL;  /* the comment, on the first line written (else alone after them) */
    long tail_len = semicolon ? text + text_len - semicolon : 0;
    long start_len = o->len;
    char num[3][NUM_MAX], value[NUM_MAX], feed_text[NUM_MAX], accel_line[NUM_MAX + 8];
    double ignored;
    for (long n = 0; n < n_points; n++) {
        const double *p = points + 7 * n;
        double f = p[0], feed = p[5], accel = p[6];
        const double at[3] = {p[1] - ox, p[2] - oy, p[3] - oz};
        const char *t[3];
        long t_len[3];
        for (int a = 0; a < 3; a++) {
            if (!isfinite(at[a])) goto decline;
            t_len[a] = fmt_fixed(num[a], at[a], 3, &ignored);
            t[a] = num[a];
        }
        int last = n == n_points - 1;
        if (last) {  /* the move's own end keeps the slicer's digits where they round to the same */
            for (int a = 0; a < 3; a++) {
                if (word_len[a] < 0) continue;
                if (same_text(word[a], word_len[a], t[a], t_len[a])) continue;  /* (the same text either way) */
                char rounded[NUM_MAX];
                int r = fmt_fixed(rounded, word_value(word[a], word_len[a]), 3, &ignored);
                if (same_text(rounded, r, t[a], t_len[a])) {
                    t[a] = word[a];
                    t_len[a] = word_len[a];
                }
            }
        }
        int changed[3], any = 0;
        for (int a = 0; a < 3; a++) {
            changed[a] = !(pos_n[a] >= 0 && same_text(t[a], t_len[a], pos_text[a], pos_n[a]));
            any |= changed[a];
        }
        if (!any) continue;  /* nowhere to go at 3 decimals: no E-only line; E carries on */
        if (!(accel_known && accel == accel_now)) {
            memcpy(accel_line, "M204 S", 6);  /* (accel > 0: its text has no sign to drop) */
            int m = 6 + fmt_fixed(accel_line + 6, accel, 0, &ignored);
            accel_line[m++] = '\n';
            if (!put(o, accel_line, m)) goto full;
            accel_now = accel;
            accel_known = 1;
        }
        if (!put(o, "G1", 2)) goto full;
        static const char axis_word[3][2] = {{' ', 'X'}, {' ', 'Y'}, {' ', 'Z'}};
        for (int a = 0; a < 3; a++) {
            if (!changed[a]) continue;
            if (!put(o, axis_word[a], 2) || !put(o, t[a], t_len[a])) goto full;
            memcpy(made[a], t[a], (size_t)t_len[a]);
            pos_text[a] = made[a];
            pos_n[a] = t_len[a];
        }
        if (has_e) {
            const char *v = value;
            long v_len;
            if (!relative_e) {
                if (last && f >= 1.0) {
                    v = word[3];
                    v_len = word_len[3];
                } else {
                    double e = e_start + f * e_delta;
                    if (!isfinite(e)) goto decline;
                    v_len = fmt_fixed(value, e, 5, &ignored);
                }
            } else {
                double e = e_carry + f * e_delta - emitted;
                if (!isfinite(e)) goto decline;
                double written;
                v_len = fmt_fixed(value, e, 5, &written);
                emitted += written - e_carry;
                e_carry = 0.0;
            }
            if (!put(o, " E", 2) || !put(o, v, v_len)) goto full;
        }
        if (!(feed_known && feed == feed_now)) {
            double written;
            int m = fmt_fixed(feed_text, feed, 1, &written);  /* (feed >= 0.1: no sign to drop) */
            if (!(feed_known && written == feed_now)) {
                if (!put(o, " F", 2) || !put(o, feed_text, m)) goto full;
                feed_now = written;
                feed_known = 1;
            }
        }
        if (tail) {
            if (!put(o, " ", 1) || !put(o, semicolon, tail_len)) goto full;
            tail = 0;
        }
        if (!put(o, "\n", 1)) goto full;
    }
    if (tail && (!put(o, semicolon, tail_len) || !put(o, "\n", 1))) goto full;
    if (relative_e) e_carry += e_delta - emitted;
    for (int a = 0; a < 3; a++) {  /* (a slot's own text stays where it is) */
        if (pos_text[a] != pos + a * POS_SLOT) {
            memcpy(pos + a * POS_SLOT, pos_text[a], (size_t)pos_n[a]);
            pos_len[a] = pos_n[a];
        }
    }
    state[0] = feed_now;
    state[1] = feed_known;
    state[2] = accel_now;
    state[3] = accel_known;
    state[4] = e_carry;
    return STOP_END;
full:
    o->len = start_len;
    return STOP_FULL;
decline:
    o->len = start_len;
    return STOP_DECLINED;
}

/* One move written as it is (feed: its modal F, NaN for none); STOP_END when written. */
static int verbatim(const char *text, long text_len, double feed, double *state, int64_t *pos_len, Out *o) {
    const char *semicolon = memchr(text, ';', (size_t)text_len);
    const char *code_end = semicolon ? semicolon : text + text_len;
    const char *word[5];
    long word_len[5];
    int has_feed = !isnan(feed);
    int g1 = 0;
    if (!plain_words(text, code_end, &g1, word, word_len) || (has_feed && !(feed >= 0.1 && feed < INFINITY))
        || (state[6] != 0.0 && !(state[5] > 0.0 && state[5] < INFINITY)))
        return STOP_DECLINED;  /* (another line form; F below 0.1: _fmt_feed's other decimals) */
    long start_len = o->len;
    char number[NUM_MAX];
    double ignored;
    int accel_back = state[6] != 0.0 && state[3] != 0.0 && !(state[2] == state[5]);
    if (accel_back) {  /* M204 S of the polylines before: the default back */
        int m = fmt_fixed(number, state[5], 0, &ignored);
        if (!put(o, "M204 S", 6) || !put(o, number, m) || !put(o, "\n", 1)) goto full;
    }
    if (has_feed && state[1] != 0.0 && state[0] != feed && word_len[4] < 0) {
        /* the F the line relies on was displaced by ours: written (writer._with_feed) */
        const char *code_last = code_end;
        while (code_last > text && (code_last[-1] == ' ' || code_last[-1] == '\t')) code_last--;
        int m = fmt_fixed(number, feed, 1, &ignored);
        if (!put(o, text, code_last - text) || !put(o, " F", 2) || !put(o, number, m)) goto full;
        if (semicolon && (!put(o, " ", 1) || !put(o, semicolon, text + text_len - semicolon))) goto full;
    } else if (!put(o, text, text_len)) {
        goto full;
    }
    if (!put(o, "\n", 1)) goto full;
    if (accel_back) {
        state[2] = state[5];
        state[3] = 1.0;
    }
    if (has_feed) {
        state[0] = feed;
        state[1] = 1.0;
    }
    for (int a = 0; a < 3; a++) pos_len[a] = POS_NONE;
    state[7] = 1.0;
    return STOP_END;
full:
    o->len = start_len;
    return STOP_FULL;
}

long write_items(long start, long end, const int64_t *kind, const int64_t *slot, const char *text,
                 const int64_t *text_at, const int64_t *point_at, const double *points, const double *moves,
                 const double *feeds, double *state, char *pos, int64_t *pos_len, char *out, long out_cap,
                 int64_t *out_len, int64_t *stop) {
    Out o = {out, out_cap, *out_len};
    long k = start;
    int why = STOP_END;
    for (; k < end; k++) {
        const char *t = text + text_at[k];
        long t_len = text_at[k + 1] - text_at[k];
        if (kind[k] == ITEM_LINE) {
            if (o.len + t_len + 1 > o.cap) { why = STOP_FULL; break; }
            put(&o, t, t_len);
            put(&o, "\n", 1);
            continue;
        }
        long j = slot[k];  /* (the item's place among the items of its kind) */
        if (kind[k] == ITEM_POLYLINE)
            why = polyline(t, t_len, points + 7 * point_at[j], point_at[j + 1] - point_at[j], moves + 5 * j, state,
                           pos, pos_len, &o);
        else if (kind[k] == ITEM_VERBATIM)
            why = verbatim(t, t_len, feeds[j], state, pos_len, &o);
        else
            why = STOP_ITEM;
        if (why != STOP_END) break;
    }
    *out_len = o.len;
    *stop = k < end ? why : STOP_END;
    return k;
}
