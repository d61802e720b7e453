"""Dense linear solves for the hot path: ``jnp.linalg.solve`` without its pivot loop.

On the CPU, ``jnp.linalg.solve`` and ``inv`` factor with LAPACK and then turn the
row interchanges into a permutation with a ``fori_loop`` of one swap per row: at
n ~ 120 that loop (about 16 small operations per row, each a separate step of XLA's
CPU runtime) cost more than the factorisation, and the solves of the Riccati doubling,
the filter's updates and the gains spent ~14 % of a whole prediction in it (XLA CPU
trace, one parameter set, 14 trials). ``pivots_to_permutation`` gets the same
permutation from a few whole-array operations instead. Factorisation, triangular
solves and derivatives (``custom_linear_solve``: the transposed solve reuses the
factors) are as in ``jnp.linalg.solve``.
"""

from __future__ import annotations

from functools import partial

import jax.numpy as jnp
from jax import lax


def pivots_to_permutation(pivots):
    """The permutation ``perm`` with ``(P A)[i] = A[perm[i]]`` from LAPACK's row
    interchanges (step ``i`` swaps rows ``i`` and ``pivots[i] >= i``), without a loop.

    Step ``i`` leaves row ``i`` final. Write ``v[j]`` for the original row at position
    ``j`` just before step ``j``: it came from the last earlier step ``j' < j`` that
    swapped with ``j`` (``pivots[j'] == j``), which moved there what it held, ``v[j']``;
    with no such step it is ``j``. So ``v`` is the root of a chain of such steps, found by
    pointer jumping (``log2 n`` gathers). Step ``i`` then takes what stands at
    ``pivots[i]``: ``v[i]`` if that is ``i`` itself, else what the last earlier step with
    the same pivot put there, ``v[that step]``, or the original row ``pivots[i]``.
    """
    n = pivots.shape[0]
    j = jnp.arange(n, dtype=pivots.dtype)
    earlier = j[:, None] < j[None, :]  # [j', j]: j' before j

    def last_earlier(hit):  # per column: the last earlier step where ``hit``, else -1
        return jnp.max(jnp.where(hit & earlier, j[:, None], -1), axis=0)

    prev = last_earlier(pivots[:, None] == j[None, :])
    v = jnp.where(prev >= 0, prev, j)
    for _ in range(max(n - 1, 1).bit_length()):
        v = v[v]
    same = last_earlier(pivots[:, None] == pivots[None, :])
    perm = jnp.where(pivots == j, v, jnp.where(same >= 0, v[jnp.maximum(same, 0)], pivots))
    # Ended by a reduction, which XLA keeps as an array: fused into the gather that uses
    # it, the lines above would be redone for each gathered element (a solve at n = 123
    # then took twice as long).
    return jnp.max(jnp.where(j[None, :] == perm[:, None], j[None, :], 0), axis=1)


def _lu_solve(lu, perm, x, transpose: bool):
    if x.ndim == 1:
        return _lu_solve(lu, perm, x[:, None], transpose)[:, 0]
    tri = partial(lax.linalg.triangular_solve, lu, left_side=True)
    if not transpose:
        x = x[perm]
        x = tri(x, lower=True, unit_diagonal=True)
        return tri(x, lower=False)
    x = tri(x, lower=False, transpose_a=True)
    x = tri(x, lower=True, unit_diagonal=True, transpose_a=True)
    return jnp.zeros_like(x).at[perm].set(x)  # P' x


def solve(a, b):
    """``jnp.linalg.solve(a, b)`` for one square ``a`` and ``b`` of shape ``(n,)`` or
    ``(n, k)``; differentiable in both (the transposed solve reuses the factors)."""
    lu, pivots, _ = lax.linalg.lu(lax.stop_gradient(a))  # the unused permutation is dropped
    perm = pivots_to_permutation(pivots)
    # One linear operator on the whole right-hand side, X -> a X (jnp.linalg.solve maps
    # over its columns instead).
    return lax.custom_linear_solve(lambda x: a @ x, b,
                                   solve=lambda _, x: _lu_solve(lu, perm, x, False),
                                   transpose_solve=lambda _, x: _lu_solve(lu, perm, x, True))


def inv(a):
    """``jnp.linalg.inv(a)`` by ``solve``."""
    return solve(a, jnp.eye(a.shape[0], dtype=a.dtype))
