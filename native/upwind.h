/* One upwind substep of the plant, shared by plant_sim._upwind_native (the plant's step) and
 * plant_sim._lockstep_native (the plant node's lockstep step): what UpwindPlant.step's NumPy path does, operation
 * for operation (the header of plant_sim/_upwind_native.c gives the operations). Compile with -ffp-contract=off.
 */
#ifndef PIDE_UPWIND_H
#define PIDE_UPWIND_H

#include <stddef.h>

#include "pairwise.h"

/* one substep in place on x (m,) and u (m, m); B (m, m), dtc (m,), mu (m * m - 1,); y: m values of scratch */
static void
pide_upwind_substep(double *x, double *u, const double *B, const double *dtc, const double *mu, double U,
                    int before, ptrdiff_t m, double *y)
{
    ptrdiff_t cells = m * m;
    if (before) {
        x[0] = U;
    }
    for (ptrdiff_t i = 0; i < m; i++) {
        y[i] = pide_pairwise_dot(B + i * m, x, m);
    }
    for (ptrdiff_t i = 0; i < m; i++) {
        double s = dtc[i] * u[i * m];
        x[i] = y[i] + s;
    }
    x[0] = U;
    for (ptrdiff_t p = 0; p < cells - 1; p++) {
        double d = u[p + 1] - u[p];
        d = d * mu[p];
        u[p] = u[p] + d;
    }
    double last = x[m - 1];
    for (ptrdiff_t i = 0; i < m; i++) {
        u[i * m + m - 1] = last;
    }
}

#endif
