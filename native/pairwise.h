/* NumPy's pairwise summation of float64 products, operation for operation.
 *
 * np.add.reduce(np.multiply(a, b)) on contiguous float64 vectors sums the products with the
 * pairwise scheme of NumPy's loops_utils.h (blocks of at most 128 values with eight running
 * sums, longer vectors split in two at a multiple of eight), starting from the identity 0.0.
 * pide_pairwise_dot does the same additions in the same order on the products as they are formed,
 * so the result is the same double; the project's tests hold it to NumPy on many lengths.
 * Compile with -ffp-contract=off: a fused multiply-add would round once instead of twice.
 */
#ifndef PIDE_PAIRWISE_H
#define PIDE_PAIRWISE_H

#include <stddef.h>

static double
pide_pairwise_block(const double *a, const double *b, ptrdiff_t n)
{
    if (n < 8) {
        double res = 0.0;
        for (ptrdiff_t i = 0; i < n; i++) {
            res += a[i] * b[i];
        }
        return res;
    }
    if (n <= 128) {
        double r[8];
        ptrdiff_t i;
        for (int j = 0; j < 8; j++) {
            r[j] = a[j] * b[j];
        }
        for (i = 8; i < n - (n % 8); i += 8) {
            for (int j = 0; j < 8; j++) {
                r[j] += a[i + j] * b[i + j];
            }
        }
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) {
            res += a[i] * b[i];
        }
        return res;
    }
    ptrdiff_t n2 = n / 2;
    n2 -= n2 % 8;
    return pide_pairwise_block(a, b, n2) + pide_pairwise_block(a + n2, b + n2, n - n2);
}

/* np.add.reduce(np.multiply(a, b)) for n >= 0 (the reduction starts from add's identity, 0.0) */
static inline double
pide_pairwise_dot(const double *a, const double *b, ptrdiff_t n)
{
    return 0.0 + pide_pairwise_block(a, b, n);
}

#endif
