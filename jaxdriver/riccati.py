"""Discrete algebraic Riccati equations by structure-preserving doubling (SDA).

One equation form serves both the LQR and the Kalman filter:

    X = A' X (I + G X)^-1 A + H,      G = G' >= 0,  H = H' >= 0.

- LQR (eq. 2): ``A = Phi``, ``G = B R^-1 B'``, ``H = Q``; ``X`` is the cost matrix.
- Kalman filter (eqs. 3-4), dual: ``A = Phi'``, ``G = C' R^-1 C`` (information form,
  so a measurement of zero precision costs nothing), ``H = Gamma Q Gamma'``;
  ``X`` is the one-step prediction covariance.

The solve is jit/vmap-able. Derivatives come from the implicit function theorem, never
from unrolling the iteration: the solves are ``custom_jvp`` functions whose tangents
solve a Stein equation through ``lax.custom_linear_solve``, so forward mode (``jvp``,
``jacfwd``) works and reverse mode (``grad``) comes by transposition. A solve that
fails returns ``ok = False``, a finite ``X`` and zero tangents, so that one bad member
does not poison a batch.

The driver's filter (``lqg.filter_covariance``) solves its DARE on the core state only.
Its first doubling steps run on the factor of the low-rank process noise
(``solve_dare_factored``); once the horizon has flushed the shift lines, the doubled
matrix ``A_k = U V'`` has low rank and the rest is an exact ``r x r`` DARE
(``_low_rank_finish``), tried only where the factor reproduces ``A_k`` to rounding.
Measurements and the alternatives tried: docs/performance.md.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SDA_MAX_ITERS = 60  # quadratic convergence: rho^(2^k); 60 covers rho up to 1 - 1e-16
# Stop when one step changes X by less than this (relative). Convergence is quadratic
# by then, so the error left is about the square of the last change: 1e-10 leaves
# ~1e-20, and saves the one or two steps a tighter tolerance would spend on rounding.
SDA_RTOL = 1e-10
RESIDUAL_RTOL = 1e-8
# Rank of A_k in the last doubling steps (``_low_rank_finish``; at most n / 3) and
# how closely the low-rank factor must reproduce A_k (relative, Frobenius): to
# rounding. Below MIN_LOW_RANK columns the factor does not fit the driver's filter
# (~25 modes left), so smaller systems double densely throughout. Rank 40 fits at the
# first or second try across the search box (tests/test_riccati.py).
LOW_RANK = 40
MIN_LOW_RANK = 25
LOW_RANK_RTOL = 1e-13
SMITH_ITERS = 48  # Stein solve: rho(Ac)^(2^k) -> 0
SMITH_RTOL = 1e-14  # Stein solve: stop once |Ac^(2^k)|_F^2 is below this


class RiccatiSolution(NamedTuple):
    X: jnp.ndarray
    ok: jnp.ndarray  # bool: converged, finite, small residual


def riccati_map(X, A, G, H):
    """One application of the Riccati operator ``A' X (I + G X)^-1 A + H``."""
    n = X.shape[0]
    return A.T @ X @ jnp.linalg.solve(jnp.eye(n) + G @ X, A) + H


def _sda_factored_step(A, G, L):
    """One doubling step with ``H = L L'`` kept as its factor (Woodbury): with
    ``Y = I + L'GL``, ``W^-1 = I - GL Y^-1 L'`` and ``H1 = L L' + (A'L) Y^-1 (A'L)'``, so
    the factor doubles its columns and no ``n x n`` inverse or product with ``H`` is
    formed: ``6 n^3 + 10 n^2 r`` flops against ``20 n^3``."""
    GL = G @ L
    Y = jnp.eye(L.shape[1]) + L.T @ GL
    R = jnp.linalg.cholesky(0.5 * (Y + Y.T))  # Y >= I: well conditioned
    Rinv = jax.scipy.linalg.solve_triangular(R, jnp.eye(L.shape[1]), lower=True)
    GLc = GL @ Rinv.T  # GL Y^-1 GL' = GLc GLc', as Y^-1 = Rinv' Rinv
    WA = A - GLc @ (Rinv @ (L.T @ A))
    WG = G - GLc @ GLc.T
    A1 = A @ WA
    G1 = G + A @ WG @ A.T
    L1 = jnp.concatenate([L, A.T @ (L @ Rinv.T)], axis=1)
    return A1, 0.5 * (G1 + G1.T), L1


def _dense_step(state):
    k, Ak, Gk, Hk, _ = state
    n = Ak.shape[0]
    # The inverse and two products, not a solve with 2n right-hand sides: XLA's CPU
    # triangular solves run at about half its matrix-product speed, so this step is
    # ~20% faster at n ~ 200. (W = I + G H has its eigenvalues >= 1, as G, H >= 0; the
    # residuals and the scipy comparisons keep the same digits.)
    Winv = jnp.linalg.inv(jnp.eye(n) + Gk @ Hk)
    WA, WG = Winv @ Ak, Winv @ Gk
    A1 = Ak @ WA
    G1 = Gk + Ak @ WG @ Ak.T
    H1 = Hk + Ak.T @ Hk @ WA
    G1 = 0.5 * (G1 + G1.T)
    H1 = 0.5 * (H1 + H1.T)
    return k + 1, A1, G1, H1, _change(H1 - Hk, H1)


def _change(dH, H):
    return jnp.linalg.norm(dH) / jnp.maximum(jnp.linalg.norm(H), 1e-300)


def _not_done(state):
    k, *_, delta = state
    return (k < SDA_MAX_ITERS) & (delta > SDA_RTOL)


def _finish_rank(n: int) -> int | None:
    """Columns of the low-rank factor for an ``n x n`` doubling, or None where the
    factor would not fit (fewer than ``MIN_LOW_RANK``): then it doubles densely."""
    rank = min(LOW_RANK, n // 3)
    return rank if rank >= MIN_LOW_RANK else None


def _low_rank_factor(A, rank: int):
    """``A ~ U V'`` with ``rank`` columns, ``V`` orthonormal and the scale in ``U`` (a
    range finder's), and whether it reproduces ``A`` to rounding (``LOW_RANK_RTOL``)."""
    omega = jnp.asarray(np.random.default_rng(0).standard_normal((A.shape[0], rank)))
    Q, _ = jnp.linalg.qr(A @ omega)  # A ~ Q (A' Q)'
    V, S, Yt = jnp.linalg.svd(A.T @ Q, full_matrices=False)
    U = Q @ Yt.T * S
    return U, V, _change(A - U @ V.T, A) <= LOW_RANK_RTOL


def _low_rank_finish(state, rank: int):
    """The rest of the doubling once ``A_k = U V'`` has rank ``rank``: from there it
    solves the DARE with data ``(A_k, G_k, H_k)``, whose solution is ``X = H_k + V Sigma
    V'`` with ``Sigma`` the solution of an ``r x r`` DARE (push-through identities on
    ``X (I + G_k X)^-1``, ``W = I + G_k H_k``):

        Sigma = beta' Sigma (I + c Sigma)^-1 beta + alpha,
        beta = V' W^-1 U,  c = V' W^-1 G_k V,  alpha = U' H_k W^-1 U,

    solved by dense doubling at ``r x r``. So the last steps cost one ``n x n`` solve in
    all instead of one each. Once the doubled horizon exceeds the delay lines, ``A_k``
    has lost their rank (on the driver's preview filter ~25 of ~120 at 1e-14). The
    factor is a range finder's, with ``V`` orthonormal and the scale in ``U``: with the
    scale in ``V`` instead, rounding-level perturbations of the driver's filter moved
    ``X`` up to ~8e-11 (relative), with it in ``U`` ~7e-12 (dense doubling ~2e-12).
    Where ``U V'`` does not reproduce ``A_k`` to rounding, one more dense step runs and
    the factor is tried again (the horizon has then passed the lines twice over), and
    if it still does not fit, the dense steps go on."""
    n = state[1].shape[0]
    factor = lambda A: _low_rank_factor(A, rank)

    def dense_then_factor(s):
        state = _dense_step(s[0])
        return (state, *factor(state[1]))

    first = (state, *factor(state[1]))
    state, U, V, fits = jax.lax.cond(~first[3] & _not_done(state), dense_then_factor,
                                     lambda s: s, first)

    def low_rank(s):
        k, _, Gk, Hk, delta = s
        X = jnp.linalg.solve(jnp.eye(n) + Gk @ Hk,
                             jnp.concatenate([U, Gk @ V], axis=1))
        X1, X2 = X[:, :rank], X[:, rank:]  # W^-1 U, W^-1 G V
        c = V.T @ X2
        alpha = U.T @ (Hk @ X1)
        small = (k, V.T @ X1, 0.5 * (c + c.T), 0.5 * (alpha + alpha.T), delta)
        Sigma = jax.lax.while_loop(_not_done, _dense_step, small)[3]
        return Hk + V @ Sigma @ V.T

    def dense(s):
        return jax.lax.while_loop(_not_done, _dense_step, s)[3]

    return jax.lax.cond(fits, low_rank, dense, state), fits


def _sda(A, G, H, L=None, rank: int | None = None):
    """The doubling; returns ``X`` and whether its last steps ran in low rank."""
    n = A.shape[0]
    k0 = 0
    if L is not None:
        # The first steps with H of low rank (its factor L), while the factor stays
        # narrower than ~2n/3 (each step doubles it); dense from there on. (One or two
        # factored steps more, to factors of 128 and 256 columns, were slower on the
        # preview core: n = 123, 37.7 -> 40.5 ms; n = 139, 54.1 -> 58.0 and 72.2 ms.)
        while 3 * L.shape[1] <= 2 * n:
            A, G, L = _sda_factored_step(A, G, L)
            k0 += 1
        H = L @ L.T
    if rank is None:
        rank = _finish_rank(n)
        low_rank = rank is not None
    else:
        low_rank = rank <= n // 3
    # Dense until the doubled horizon 2^k has passed the shift lines (shorter than n)
    # once; then with A_k in low rank (``_low_rank_finish``).
    k_switch = max(k0, math.ceil(math.log2(n))) if low_rank else SDA_MAX_ITERS

    def dense_until_switch(s):
        return (s[0] < k_switch) & _not_done(s)

    state = (k0, A, G, H, jnp.asarray(jnp.inf, A.dtype))
    state = jax.lax.while_loop(dense_until_switch, _dense_step, state)
    if not low_rank:
        return state[3], jnp.asarray(False)
    return jax.lax.cond(state[4] > SDA_RTOL, lambda s: _low_rank_finish(s, rank),
                        lambda s: (s[3], jnp.asarray(False)), state)


def _check(X, A, G, H):
    res = jnp.linalg.norm(riccati_map(X, A, G, H) - X)
    ok = jnp.all(jnp.isfinite(X)) & (res <= RESIDUAL_RTOL * jnp.maximum(jnp.linalg.norm(X), 1.0))
    return ok


def _solve_impl(A, G, H, L=None):
    X, _ = _sda(A, G, H, L)
    ok = _check(X, A, G, H)
    return RiccatiSolution(jnp.where(ok, X, jnp.zeros_like(X)), ok)


def closed_loop(X, A, G):
    """``Ac = (I + G X)^-1 A``: the derivative of the Riccati map at X is ``Ac' dX Ac``."""
    n = X.shape[0]
    return jnp.linalg.solve(jnp.eye(n) + G @ X, A)


def _smith(Ac, Q):
    """``L = Ac L Ac' + Q`` by Smith doubling, ``L_(k+1) = L_k + A_k L_k A_k'``, ``A_(k+1)
    = A_k^2`` (requires rho(Ac) < 1). It stops once ``|A_k|_F^2 <= SMITH_RTOL``, which
    bounds the next increment relative to ``L_k``: a test on ``A_k`` alone, so that
    right-hand sides batched against one ``Ac`` (tangents under ``jacfwd``) share one
    loop and its powers. Once ``2^k`` has passed the shift lines ``A_k = U V'`` has low
    rank, and ``L = L_k + U Sigma U'`` with ``Sigma = (V'U) Sigma (V'U)' + V' L_k V``, an
    ``r x r`` equation (``_finish_rank``)."""

    def going(state):
        k, Ak, _ = state
        return (k < SMITH_ITERS) & (jnp.sum(Ak * Ak) > SMITH_RTOL)

    def body(state):
        k, Ak, L = state
        return k + 1, Ak @ Ak, L + Ak @ L @ Ak.T

    n = Ac.shape[0]
    rank = _finish_rank(n)
    state = (0, Ac, Q)
    if rank is None:
        return jax.lax.while_loop(going, body, state)[2]
    k_switch = math.ceil(math.log2(n))
    state = jax.lax.while_loop(lambda s: (s[0] < k_switch) & going(s), body, state)
    U, V, fits = _low_rank_factor(state[1], rank)

    def low_rank(s):
        k, _, L = s
        Sigma = jax.lax.while_loop(going, body, (k, V.T @ U, V.T @ L @ V))[2]
        return L + U @ (0.5 * (Sigma + Sigma.T)) @ U.T

    return jax.lax.cond(fits & going(state), low_rank,
                        lambda s: jax.lax.while_loop(going, body, s)[2], state)


def _stein_linear_solve(Ac, rhs):
    """The ``L`` of ``L = Ac L Ac' + rhs`` as a linear solve in ``rhs`` whose transpose,
    ``Lam = Ac' Lam Ac + rhs``, is the same doubling on ``Ac'``: forward mode solves the
    one, reverse mode (by transposition) the other."""
    return jax.lax.custom_linear_solve(
        lambda L: L - Ac @ L @ Ac.T, rhs,
        solve=lambda _, b: _smith(Ac, b),
        transpose_solve=lambda _, b: _smith(Ac.T, b))


@jax.custom_jvp
def solve_stein(Ac, Q):
    """Solve the Stein (discrete Lyapunov) equation ``L = Ac L Ac' + Q`` by Smith doubling
    (requires rho(Ac) < 1).

    Args:
      Ac: (n, n). Q: (n, n).
    Returns:
      ``L`` (n, n). Derivatives by the implicit function theorem: ``dL = Ac dL Ac' +
      dAc L Ac' + Ac L dAc' + dQ``, the same Stein equation in the tangent.
    """
    return _smith(Ac, Q)


@solve_stein.defjvp
def _solve_stein_jvp(primals, tangents):
    Ac, Q = primals
    dAc, dQ = tangents
    L = solve_stein(Ac, Q)
    step = dAc @ L @ Ac.T
    return L, _stein_linear_solve(Ac, step + step.T + dQ)


def _tangent(sol: RiccatiSolution, A, G, dA, dG, dH):
    """``dX`` of the DARE solution ``X = F(X; A, G, H)``, ``F`` the Riccati map: the
    fixed point's tangent solves ``dX = Ac' dX Ac + dF`` (``Ac = closed_loop``, ``dF``
    the map's tangent at fixed ``X``). Zero where the solve failed."""
    X, ok = sol
    # A failed solve's data may be NaN and its Ac unstable: its tangent (and, transposed,
    # its cotangent) runs on zero data instead (X is zero there already), so Ac = 0
    # and dX = 0, finite.
    A, G = (jnp.where(ok, M, 0.0) for M in (A, G))
    _, dF = jax.jvp(lambda a, g, h: riccati_map(X, a, g, h), (A, G, jnp.zeros_like(X)),
                    (dA, dG, dH))
    dX = _stein_linear_solve(closed_loop(X, A, G).T, jnp.where(ok, 0.5 * (dF + dF.T), 0.0))
    return RiccatiSolution(dX, _no_tangent(ok))


def _no_tangent(x):
    return np.zeros(np.shape(x), jax.dtypes.float0)


@jax.custom_jvp
def _solve(A, G, H):
    return _solve_impl(A, G, H)


@_solve.defjvp
def _solve_jvp(primals, tangents):
    A, G, H = primals
    sol = _solve(A, G, H)
    return sol, _tangent(sol, A, G, *tangents)


@jax.custom_jvp
def _solve_factored(A, G, L):
    return _solve_impl(A, G, L @ L.T, L)


@_solve_factored.defjvp
def _solve_factored_jvp(primals, tangents):
    A, G, L = primals
    dA, dG, dL = tangents
    sol = _solve_factored(A, G, L)
    dLLt = dL @ L.T
    return sol, _tangent(sol, A, G, dA, dG, dLLt + dLLt.T)  # H = L L'


def solve_dare(A, G, H) -> RiccatiSolution:
    """Stabilising solution of ``X = A' X (I + G X)^-1 A + H`` (SDA, implicit adjoint).

    Args:
      A: (n, n). G, H: (n, n) symmetric positive semi-definite.
    Returns:
      ``RiccatiSolution(X, ok)``; where ``ok`` is False, ``X`` is zero (finite).
    """
    return _solve(A, G, H)


def solve_dare_factored(A, G, L) -> RiccatiSolution:
    """``solve_dare(A, G, L @ L.T)`` for ``H`` given by a factor ``L`` (n, r) of low rank
    (a process-noise covariance ``Gamma Q Gamma'``): the first doubling steps then work on
    the factor, ~20 % fewer flops on the driver's filter. Same solution and gradients
    (to ``L`` through ``H = L L'``)."""
    return _solve_factored(A, G, L)


def lqr_gain(Phi, B, Q, R) -> tuple[jnp.ndarray, jnp.ndarray]:
    """LQR gain ``K = (R + B'XB)^-1 B'XA`` of ``min sum x'Qx + u'Ru``, ``u = -K x``."""
    sol = solve_dare(Phi, B @ jnp.linalg.solve(R, B.T), Q)
    X = sol.X
    K = jnp.linalg.solve(R + B.T @ X @ B, B.T @ X @ Phi)
    return K, sol.ok


def kalman_gain(Phi, Gam, Qn, C, precision) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Steady-state current-estimator Kalman gain in information form.

    ``M = P C' (C P C' + R)^-1 = (I + P C'R^-1C)^-1 P C' R^-1`` with ``R^-1 =
    diag(precision)``; a zero precision (masked measurement) gives a zero column.
    Returns ``(M, P, ok)`` with ``P`` the prediction covariance.
    """
    sol = solve_dare(Phi.T, (C.T * precision) @ C, Gam @ Qn @ Gam.T)
    return current_gain(sol.X, C, precision), sol.X, sol.ok


def current_gain(P, C, precision, c_times=None):
    """``M = P C' (C P C' + R)^-1`` for the prediction covariance ``P``, ``R^-1 =
    diag(precision)``: zero precision, zero column. Written ``M' = W (I + S W)^-1 C P``
    with ``S = C P C'``, ``W = R^-1``: a system of the measurements' size, not the
    state's, and no ``R`` (infinite where a point is masked). ``c_times``, where given,
    is ``X -> C @ X`` by structure."""
    m = C.shape[0]
    times = (lambda X: C @ X) if c_times is None else c_times
    CP = times(P)
    S = times(CP.T).T
    return (precision[:, None] * jnp.linalg.solve(jnp.eye(m) + S * precision, CP)).T
