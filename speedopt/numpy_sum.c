/* numpy's sum of n contiguous doubles (ndarray.sum, np.add.reduce) without the 0.0 it starts
   from: sequential below 8 values, eight running sums up to 128, longer arrays halved at a
   multiple of 8.  Put before the kernels that reproduce a numpy sum (CKernel's ``prelude`` in
   speedopt/numeric.py), so that they share this one copy. */
static double np_pairwise_sum(const double *x, long n)
{
    if (n < 8) {
        double res = 0.0;
        for (long i = 0; i < n; i++)
            res += x[i];
        return res;
    }
    if (n <= 128) {
        double r[8];
        long i;
        for (int q = 0; q < 8; q++)
            r[q] = x[q];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int q = 0; q < 8; q++)
                r[q] += x[i + q];
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++)
            res += x[i];
        return res;
    }
    long half = n / 2;
    half -= half % 8;
    return np_pairwise_sum(x, half) + np_pairwise_sum(x + half, n - half);
}

