"""Small dense linear algebra for the per-frame kernels, compiled with numba.

The per-frame solves are of order 8 to 40 (the projection's Newton system, the muscle solve's box QP). At that
size a library call costs more in entry overhead than the arithmetic, and a plain dot-product Cholesky is bound
by the latency of its additions. :func:`cholesky` is the right-looking (outer-product) form on the upper factor,
whose inner loop runs along contiguous rows with no reduction, so it vectorises; each entry still receives its
updates in the textbook order, so the factor equals LAPACK's to round-off.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Fast-math flags for the kernels' sums: LLVM may reorder them ("reassoc") and fuse multiply-adds ("contract"), so
#: that a reduction runs on SIMD lanes; no other flag, so NaN and infinity keep their meaning. The sums' rounding
#: then depends on the order LLVM picks for the CPU, as BLAS's does; the live and offline paths run the same
#: kernels, so they still agree bit for bit.
REDUCE = {"reassoc", "contract"}


@njit(cache=True)
def cholesky(a, u):
    """u <- the upper Cholesky factor of the symmetric ``a`` (a = u^T u; only a's upper triangle is read, ``a`` is
    left alone). Returns False, with u undefined, if ``a`` is not positive definite."""
    n = a.shape[0]
    for i in range(n):
        for k in range(i, n):
            u[i, k] = a[i, k]
    for j in range(n):
        d = u[j, j]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        u[j, j] = d
        inv = 1.0 / d
        for k in range(j + 1, n):
            u[j, k] *= inv
        for i in range(j + 1, n):
            f = u[j, i]
            for k in range(i, n):
                u[i, k] -= f * u[j, k]
    return True


@njit(cache=True)
def cholesky_substitute(u, b, out):
    """out <- (u^T u)^-1 b for an upper factor u from :func:`cholesky`."""
    n = u.shape[0]
    for i in range(n):                       # u^T z = b
        v = b[i]
        for k in range(i):
            v -= u[k, i] * out[k]
        out[i] = v / u[i, i]
    for i in range(n - 1, -1, -1):           # u x = z
        v = out[i]
        for k in range(i + 1, n):
            v -= u[i, k] * out[k]
        out[i] = v / u[i, i]


@njit(cache=True, fastmath=REDUCE)
def dot(a, b, n):
    """sum(a[:n] * b[:n]) on SIMD lanes (the order of the additions is LLVM's: see REDUCE)."""
    total = 0.0
    for i in range(n):
        total += a[i] * b[i]
    return total
