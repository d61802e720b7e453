"""The loop-free LU solve (jaxdriver.linalg) against numpy and scipy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jaxdriver  # noqa: F401  (float64)
from jaxdriver import linalg


def swaps_reference(pivots):
    """LAPACK's row interchanges applied one by one."""
    perm = np.arange(len(pivots))
    for i, k in enumerate(pivots):
        perm[i], perm[k] = perm[k], perm[i]
    return perm


@pytest.mark.parametrize("n", [1, 2, 3, 8, 33, 123])
def test_permutation_matches_the_swaps(n):
    rng = np.random.default_rng(n)
    perm_jit = jax.jit(linalg.pivots_to_permutation)
    cases = [np.arange(n), np.full(n, n - 1).clip(np.arange(n))]  # none; all to the last
    cases += [np.array([rng.integers(i, n) for i in range(n)]) for _ in range(30)]
    for piv in cases:
        got = np.asarray(perm_jit(jnp.asarray(piv, jnp.int32)))
        np.testing.assert_array_equal(got, swaps_reference(piv))


def test_permutation_reproduces_scipy_lu():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((60, 60))
    lu, piv = sl.lu_factor(A)
    perm = np.asarray(linalg.pivots_to_permutation(jnp.asarray(piv, jnp.int32)))
    L = np.tril(lu, -1) + np.eye(60)
    np.testing.assert_allclose(A[perm], L @ np.triu(lu), atol=1e-12)


@pytest.mark.parametrize("n, k", [(1, 1), (7, 1), (50, 3), (123, 80)])
def test_solve_and_inv_match_numpy(n, k):
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n))  # needs pivoting
    B = rng.standard_normal((n, k))
    x = np.asarray(jax.jit(linalg.solve)(A, B))
    ref = np.linalg.solve(A, B)
    assert np.abs(x - ref).max() <= 1e-10 * np.abs(ref).max()
    v = np.asarray(linalg.solve(jnp.asarray(A), jnp.asarray(B[:, 0])))
    assert v.shape == (n,)
    assert np.abs(v - ref[:, 0]).max() <= 1e-10 * np.abs(ref).max()
    Ainv = np.asarray(linalg.inv(jnp.asarray(A)))
    assert np.abs(Ainv - np.linalg.inv(A)).max() <= 1e-10 * np.abs(np.linalg.inv(A)).max()


def test_solve_has_no_loop():
    """The point of the module: no per-row loop in the compiled solve (jnp.linalg.solve
    has one on the CPU)."""
    A = jnp.eye(40) + 0.1
    text = jax.jit(linalg.solve).lower(A, A).compile().as_text()
    assert " while(" not in text


@pytest.mark.parametrize("vector", [False, True])
def test_solve_gradient_matches_finite_differences(vector):
    rng = np.random.default_rng(3)
    A = rng.standard_normal((6, 6)) + 3 * np.eye(6)
    B = rng.standard_normal((6, 2))
    W = rng.standard_normal((6, 2))

    def f(A, B):
        x = linalg.solve(A, B[:, 0] if vector else B)
        return jnp.sum(jnp.sin(x) * (W[:, 0] if vector else W))

    gA, gB = jax.grad(f, argnums=(0, 1))(jnp.asarray(A), jnp.asarray(B))
    h = 1e-6
    for arg, g in ((0, gA), (1, gB)):
        X = (A, B)[arg]
        fd = np.zeros_like(X)
        for idx in np.ndindex(X.shape):
            dX = np.zeros_like(X)
            dX[idx] = h
            args_p = [A, B]
            args_m = [A, B]
            args_p[arg] = X + dX
            args_m[arg] = X - dX
            fd[idx] = (f(*args_p) - f(*args_m)) / (2 * h)
        assert np.abs(np.asarray(g) - fd).max() <= 1e-7 * max(np.abs(fd).max(), 1.0)
