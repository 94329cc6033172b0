/* numpy's own float64 loops of the functions a kernel shares with its numpy reference (np.tan,
   np.sin, np.arctan2, np.arccos, np.power), called from C for one value or many.  numpy may compute them
   with SIMD code of its own instead of libm (on AVX-512 machines: SVML, which differs from libm
   in the last bit), so a kernel that calls libm is numpy's to the bit on some machines only; one
   that calls numpy's loops is numpy's everywhere.  Put before the kernels that use np_tan and the
   others (CKernel's ``prelude`` in speedopt/numeric.py: NUMPY_LOOPS), which gives set_numpy_loops
   the loops' addresses, read off the ufunc objects, when it loads the library.  Until then, and
   for any loop it could not read, libm's function stands in (that kernel's exactness check then
   decides whether it is used).  The enum's order is speedopt.numeric.NUMPY_LOOP_UFUNCS'. */

#include <math.h>
#include <stdint.h>

enum { NP_TAN, NP_SIN, NP_ARCTAN2, NP_ARCCOS, NP_POWER, NP_LOOP_COUNT };

/* numpy's PyUFuncGenericFunction: (args, dimensions, steps, data) */
typedef void (*numpy_loop)(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data);

static void libm_unary(char **args, const intptr_t *dimensions, const intptr_t *steps, double (*f)(double))
{
    for (intptr_t i = 0; i < dimensions[0]; i++)
        *(double *)(args[1] + i * steps[1]) = f(*(const double *)(args[0] + i * steps[0]));
}

static void libm_tan(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data)
{
    (void)data;
    libm_unary(args, dimensions, steps, tan);
}

static void libm_sin(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data)
{
    (void)data;
    libm_unary(args, dimensions, steps, sin);
}

static void libm_acos(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data)
{
    (void)data;
    libm_unary(args, dimensions, steps, acos);
}

static void libm_binary(char **args, const intptr_t *dimensions, const intptr_t *steps,
                        double (*f)(double, double))
{
    for (intptr_t i = 0; i < dimensions[0]; i++)
        *(double *)(args[2] + i * steps[2]) =
            f(*(const double *)(args[0] + i * steps[0]), *(const double *)(args[1] + i * steps[1]));
}

static void libm_atan2(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data)
{
    (void)data;
    libm_binary(args, dimensions, steps, atan2);
}

static void libm_pow(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data)
{
    (void)data;
    libm_binary(args, dimensions, steps, pow);
}

static numpy_loop np_loop[NP_LOOP_COUNT] = {libm_tan, libm_sin, libm_atan2, libm_acos, libm_pow};
static void *np_loop_data[NP_LOOP_COUNT];

/* loops[k], data[k]: ufunc k's float64 loop and its data (a null loop keeps libm's). */
void set_numpy_loops(void *const *loops, void *const *data)
{
    for (int k = 0; k < NP_LOOP_COUNT; k++)
        if (loops[k]) {
            np_loop[k] = (numpy_loop)loops[k];
            np_loop_data[k] = data[k];
        }
}

/* y[i] = f_k(x[i]) for n contiguous values (x and y distinct or the same array, as numpy allows). */
static void np_unary_many(int k, const double *x, double *y, intptr_t n)
{
    char *args[2] = {(char *)x, (char *)y};
    const intptr_t steps[2] = {sizeof(double), sizeof(double)};
    np_loop[k](args, &n, steps, np_loop_data[k]);
}

static double np_unary(int k, double x)
{
    double y;
    np_unary_many(k, &x, &y, 1);
    return y;
}

static double np_tan(double x) { return np_unary(NP_TAN, x); }
static double np_sin(double x) { return np_unary(NP_SIN, x); }
static double np_acos(double x) { return np_unary(NP_ARCCOS, x); }

static double np_binary(int k, double a, double b)
{
    double out;
    char *args[3] = {(char *)&a, (char *)&b, (char *)&out};
    const intptr_t n = 1, steps[3] = {sizeof(double), sizeof(double), sizeof(double)};
    np_loop[k](args, &n, steps, np_loop_data[k]);
    return out;
}

static double np_atan2(double y, double x) { return np_binary(NP_ARCTAN2, y, x); }
/* np.power of two float64 values (an array ** 3 is np.power: numpy special-cases only the
   exponents -1, 0, 0.5, 1 and 2) */
static double np_pow(double x, double y) { return np_binary(NP_POWER, x, y); }
