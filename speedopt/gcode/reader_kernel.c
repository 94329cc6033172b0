/* The reader's commonest lines read at once (reader.py, parse_gcode, the reference): a whole line
 * that is a plain G0 or G1 move with X Y Z E F words only (plain_move.c, without a comment) gives
 * its G and its numbers, read by strtod (correctly rounded, as Python's float of the same text).
 * Every other line is left to the reader, which also says what is wrong with a line (a word given
 * twice, a number out of range); so is a number of more than WORD_TEXT_MAX characters. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define WORD_TEXT_MAX 63
#define MAX_MAGNITUDE_MM 1e6  /* reader.MAX_MAGNITUDE_MM: a larger number is the reader's to reject */

static const double EXACT_POWER10[23] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11,
                                         1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* float(text) of a plain number of at most WORD_TEXT_MAX characters.  Where its digits (leading
 * zeros aside) are at most 15 and its decimals at most 22, the digits as an integer (< 2**53,
 * exact) over 10**decimals (exact): one correctly rounded division of the number's exact value,
 * as Python's float rounds it (Clinger's fast path); else strtod. */
static double number_value(const char *text, long len) {
    const char *p = text, *end = text + len;
    int negative = *p == '-';
    if (*p == '-' || *p == '+') p++;
    uint64_t digits = 0;
    int significant = 0, decimals = 0, after_point = 0;
    for (; p < end; p++) {
        if (*p == '.') {
            after_point = 1;
            continue;
        }
        digits = digits * 10 + (uint64_t)(*p - '0');
        if (digits) significant++;
        decimals += after_point;
        if (significant > 15 || decimals > 22) {
            char copy[WORD_TEXT_MAX + 1];
            memcpy(copy, text, (size_t)len);
            copy[len] = 0;
            return strtod(copy, NULL);
        }
    }
    double magnitude = (double)digits / EXACT_POWER10[decimals];
    return negative ? -magnitude : magnitude;
}

/* For each line i (bytes start[i]..end[i] of text): linear[i] = 1 for a G0 such move, 2 for a G1,
 * 0 for another line; the moves' X Y Z E F (NaN where absent) in values, five a move, in order.
 * Returns how many lines are such moves. */
long scan_linear(long n, const char *text, const int64_t *start, const int64_t *end, int64_t *linear,
                 double *values) {
    long found = 0;
    for (long i = 0; i < n; i++) {
        const char *word[5];
        long word_len[5];
        double *v = values + 5 * found;
        int g1 = 0, ok = plain_words(text + start[i], text + end[i], &g1, word, word_len);
        for (int a = 0; ok && a < 5; a++) {
            if (word_len[a] < 0) {
                v[a] = NAN;
            } else if (word_len[a] > WORD_TEXT_MAX) {
                ok = 0;
            } else {
                v[a] = number_value(word[a], word_len[a]);
                if (!(fabs(v[a]) <= MAX_MAGNITUDE_MM)) ok = 0;  /* (the reader's error to raise) */
            }
        }
        linear[i] = ok ? 1 + g1 : 0;
        found += ok;
    }
    return found;
}
