/* Put before toppra_kernel.c for its AVX-512 build (speedopt.timing.kernel.KERNEL_AVX512). */
#define TOPP_AVX512 1
