/* The reader's plain move, _PLAIN_MOVE of reader.py, as both kernels read it (a prelude of
 * reader_kernel.c and writer_kernel.c): "G0" or "G1", then words X Y Z E F apart by blanks, in
 * any order, each at most once, a number each ([-+]?+(?:\d++(?:\.\d*+)?+|\.\d++)), blanks at
 * either end.  It takes in every _LINEAR_MOVE line (the same words).  ASCII digits only: a line
 * of other digits (Python's \d takes them) is left to Python. */
#include <stdint.h>
#include <string.h>

static int plain_digit(char c) { return c >= '0' && c <= '9'; }

/* The length of a plain number at p (0: none). */
static long plain_number(const char *p, const char *end) {
    const char *q = p;
    if (q < end && (*q == '-' || *q == '+')) q++;
    if (q < end && plain_digit(*q)) {
        while (q < end && plain_digit(*q)) q++;
        if (q < end && *q == '.') {
            q++;
            while (q < end && plain_digit(*q)) q++;
        }
        return q - p;
    }
    if (q < end && *q == '.') {
        const char *first = ++q;
        while (q < end && plain_digit(*q)) q++;
        return q > first ? q - p : 0;
    }
    return 0;
}

/* Whether p..end is such a move: then *g1 says G1 (else G0) and word[a], word_len[a] are the number
 * texts of X Y Z E F (a = 0..4; word_len -1 where absent). */
static int plain_words(const char *p, const char *end, int *g1, const char **word, long *word_len) {
    static const char letters[5] = {'X', 'Y', 'Z', 'E', 'F'};
    for (int a = 0; a < 5; a++) word_len[a] = -1;
    while (p < end && (*p == ' ' || *p == '\t')) p++;
    if (end - p < 2 || p[0] != 'G' || (p[1] != '0' && p[1] != '1')) return 0;
    *g1 = p[1] == '1';
    p += 2;
    for (;;) {
        const char *q = p;
        while (q < end && (*q == ' ' || *q == '\t')) q++;
        if (q == end) return 1;  /* (blanks at the end, or none) */
        if (q == p) return 0;    /* (a word needs blanks before it) */
        int a = 0;
        while (a < 5 && *q != letters[a]) a++;
        if (a == 5 || word_len[a] >= 0) return 0;  /* (another letter, or a word given twice) */
        long n = plain_number(q + 1, end);
        if (n == 0) return 0;
        word[a] = q + 1;
        word_len[a] = n;
        p = q + 1 + n;
    }
}
