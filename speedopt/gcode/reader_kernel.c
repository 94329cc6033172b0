/* The reader's commonest lines read at once (reader.py, parse_gcode, the reference): a whole line
 * that is a plain G0 or G1 move with X Y Z E F words only (any order, each once; _PLAIN_MOVE's
 * form, without a comment) gives its G and its numbers, read by strtod (correctly rounded, as
 * Python's float of the same text).  Every other line is left to the reader, which also says what
 * is wrong with a line (a word given twice, a number out of range): ASCII digits only (Python's
 * \d takes others too), numbers of at most WORD_TEXT_MAX characters. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define WORD_TEXT_MAX 63
#define MAX_MAGNITUDE_MM 1e6  /* reader.MAX_MAGNITUDE_MM: a larger number is the reader's to reject */

static int digit(char c) { return c >= '0' && c <= '9'; }

/* The length of [-+]?+(?:\d++(?:\.\d*+)?+|\.\d++) at p (0: no match). */
static long plain_number(const char *p, const char *end) {
    const char *q = p;
    if (q < end && (*q == '-' || *q == '+')) q++;
    if (q < end && digit(*q)) {
        while (q < end && digit(*q)) q++;
        if (q < end && *q == '.') {
            q++;
            while (q < end && digit(*q)) q++;
        }
        return q - p;
    }
    if (q < end && *q == '.') {
        const char *first = ++q;
        while (q < end && digit(*q)) q++;
        return q > first ? q - p : 0;
    }
    return 0;
}

/* For each line i (bytes start[i]..end[i] of text): linear[i] = 1 where it is such a move, and
 * values[6 i..6 i + 5] its G (0 or 1) and X Y Z E F (NaN where absent); else linear[i] = 0.
 * Returns how many lines are such moves. */
long scan_linear(long n, const char *text, const int64_t *start, const int64_t *end, int64_t *linear,
                 double *values) {
    static const char letters[5] = {'X', 'Y', 'Z', 'E', 'F'};
    long found = 0;
    for (long i = 0; i < n; i++) {
        const char *p = text + start[i], *stop = text + end[i];
        double *v = values + 6 * i;
        linear[i] = 0;
        while (p < stop && (*p == ' ' || *p == '\t')) p++;
        if (stop - p < 2 || p[0] != 'G' || (p[1] != '0' && p[1] != '1')) continue;
        v[0] = p[1] == '1' ? 1.0 : 0.0;
        p += 2;
        int seen = 0, ok = 1;
        for (int a = 0; a < 5; a++) v[a + 1] = NAN;
        for (;;) {
            const char *q = p;
            while (q < stop && (*q == ' ' || *q == '\t')) q++;
            if (q == stop) { p = q; break; }  /* (trailing blanks) */
            if (q == p) { ok = 0; break; }  /* (a word needs blanks before it) */
            int a = 0;
            while (a < 5 && *q != letters[a]) a++;
            long len = a < 5 ? plain_number(q + 1, stop) : 0;
            if (len == 0 || len > WORD_TEXT_MAX || (seen & (1 << a))) { ok = 0; break; }
            char number[WORD_TEXT_MAX + 1];
            memcpy(number, q + 1, (size_t)len);
            number[len] = 0;
            double value = strtod(number, NULL);
            if (!(fabs(value) <= MAX_MAGNITUDE_MM)) { ok = 0; break; }
            v[a + 1] = value;
            seen |= 1 << a;
            p = q + 1 + len;
        }
        if (ok && p == stop) {
            linear[i] = 1;
            found++;
        }
    }
    return found;
}
