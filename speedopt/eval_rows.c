/* A compiled CasADi Function evaluated on N states, one call per state, reading and writing the
 * rows of numpy arrays in place (speedopt.numeric.BatchEvaluator).  CasADi's own Function.map
 * does the same loop, but is fed through bound buffers in chunks of fixed sizes: copies in and
 * out and a few tens of microseconds per chunk, more than the evaluation of a short batch.
 *
 * fn: the generated function, int fn(const double **arg, double **res, casadi_int *iw, double *w,
 * int mem); in[j] / out[j]: input j's (N, in_width[j]) and output j's (N, out_width[j]) arrays,
 * C-contiguous; arg, res, iw, w: the work the function asks for (its _work sizes).  Returns the
 * first non-zero status of a call (0: all evaluated). */

#include <stdint.h>

typedef long long casadi_int; /* as CasADi's generated code defines it (checked when loading) */
typedef int (*casadi_function)(const double **arg, double **res, casadi_int *iw, double *w, int mem);

int eval_rows(void *fn, int64_t n, int64_t n_in, const double *const *in, const int64_t *in_width,
              int64_t n_out, double *const *out, const int64_t *out_width, const double **arg,
              double **res, casadi_int *iw, double *w)
{
    casadi_function f = (casadi_function)fn;
    for (int64_t i = 0; i < n; i++) {
        for (int64_t j = 0; j < n_in; j++)
            arg[j] = in[j] + i * in_width[j];
        for (int64_t j = 0; j < n_out; j++)
            res[j] = out[j] + i * out_width[j];
        int status = f(arg, res, iw, w, 0);
        if (status != 0)
            return status;
    }
    return 0;
}
