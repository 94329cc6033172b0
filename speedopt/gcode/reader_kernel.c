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

/* For each line i (bytes start[i]..end[i] of text): linear[i] = 1 where it is such a move, and
 * values[6 i..6 i + 5] its G (0 or 1) and X Y Z E F (NaN where absent); else linear[i] = 0.
 * Returns how many lines are such moves. */
long scan_linear(long n, const char *text, const int64_t *start, const int64_t *end, int64_t *linear,
                 double *values) {
    long found = 0;
    for (long i = 0; i < n; i++) {
        const char *p = text + start[i], *stop = text + end[i];
        double *v = values + 6 * i;
        linear[i] = 0;
        const char *word[5];
        long word_len[5];
        int g1 = 0, ok = plain_words(p, stop, &g1, word, word_len);
        v[0] = g1 ? 1.0 : 0.0;
        for (int a = 0; ok && a < 5; a++) {
            if (word_len[a] < 0) {
                v[a + 1] = NAN;
                continue;
            }
            if (word_len[a] > WORD_TEXT_MAX) {
                ok = 0;
                break;
            }
            char number[WORD_TEXT_MAX + 1];
            memcpy(number, word[a], (size_t)word_len[a]);
            number[word_len[a]] = 0;
            v[a + 1] = strtod(number, NULL);
            if (!(fabs(v[a + 1]) <= MAX_MAGNITUDE_MM)) ok = 0;  /* (the reader's error to raise) */
        }
        if (ok) {
            linear[i] = 1;
            found++;
        }
    }
    return found;
}
