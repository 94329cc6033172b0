/* Which code a kernel with AVX2 vector paths runs: ``want`` 0 the scalar code; otherwise the
   vectors where the kernel compiled them (``built``, its own macro) and the processor has AVX2
   (0 or 1).  Put before those kernels (CKernel's ``prelude`` in speedopt/numeric.py), so that
   they share this one copy; each kernel makes its choice at its first call. */
static int vector_choice(int want, int built)
{
    if (want == 0 || !built)
        return 0;
#if defined(__x86_64__) || defined(__i386__)
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") ? 1 : 0;
#else
    return 0;
#endif
}
