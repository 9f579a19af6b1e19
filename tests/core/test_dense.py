"""The small dense Cholesky of the per-frame kernels, against numpy's LAPACK on the sizes the kernels use."""

from __future__ import annotations

import numpy as np
import pytest

from streamer.core.dense import cholesky, cholesky_substitute


@pytest.mark.parametrize("n", [1, 2, 8, 16, 38])
def test_factor_and_solve_equal_lapack(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(3 * n, n))
    matrix = a.T @ a + 1e-3 * np.eye(n)
    rhs = rng.normal(size=n)
    factor = np.empty((n, n))
    assert cholesky(matrix, factor)
    np.testing.assert_allclose(np.triu(factor), np.linalg.cholesky(matrix).T, rtol=1e-10, atol=1e-12)
    out = np.empty(n)
    cholesky_substitute(factor, rhs, out)
    np.testing.assert_allclose(out, np.linalg.solve(matrix, rhs), rtol=1e-8, atol=1e-10)


def test_not_positive_definite_is_reported():
    matrix = np.array([[1.0, 2.0], [2.0, 1.0]])   # eigenvalues 3 and -1
    assert not cholesky(matrix, np.empty((2, 2)))
    assert not cholesky(np.zeros((3, 3)), np.empty((3, 3)))
