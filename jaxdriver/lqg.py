"""The LQG driver (MODEL.md §7, eqs. 2-5): LQR gain, steady-state current-estimator
Kalman gain, and the prediction from base time to the present."""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdriver.forcing import TARGET_FILTER
from jaxdriver.plant import (
    CONTROLLED_STATES,
    FILTER_STATES,
    FT,
    DriverModel,
    Sizes,
    core_states,
    h_times,
    phi_times,
    register_states,
    target_states,
)
from jaxdriver.riccati import current_gain, solve_dare, solve_dare_factored


class DriverGains(NamedTuple):
    """Gains of one driver on one trial.

    K: LQR gain on the real-time state, ``delta_hat = -K x_hat(k|k)``.
    M: Kalman gain at base time (current estimator).
    A_bar: ``(I - M H) Phi``, the estimator's own dynamics.
    B_bar: ``(I - M H) Gamma_u``, how a past command enters the estimate.
    kappa0: ``-K Phi^D``: the command's dependence on the base-time estimate.
    kappa: ``kappa[j] = -K Phi^(D-1-j) Gamma_u`` for the commands issued at ``k-D+j``,
      ``j < D`` (zero beyond D).
    ok: both Riccati solves converged.
    """

    K: jnp.ndarray
    M: jnp.ndarray
    A_bar: jnp.ndarray
    B_bar: jnp.ndarray
    kappa0: jnp.ndarray
    kappa: jnp.ndarray
    ok: jnp.ndarray


def preview_lqr_gain(model: DriverModel, q_delta, sizes: Sizes):
    """LQR gain (eq. 2, ``q_e = 1``) on the real-time state, split by structure.

    The command moves only the vehicle and neuromuscular states ``c``; the forcing
    filters ``f`` and the target register ``r`` evolve on their own, ``r`` as a shift
    line fed by ``f``. The Riccati solution's ``cc`` block is then a 6-state DARE, and
    the ``c x (f, r)`` block ``X_ce`` solves ``X_ce = Acl' (X_cc A_ce + X_ce A_e) +
    C_c' C_e`` (``Acl`` the closed loop of the ``c`` part). Along the shift line that is
    the classical preview recursion ``X_r[:, j] = Acl' X_r[:, j-1] + C_c' C_r[j]``; for
    the 16 filter states a small Stein equation remains. The ``ee`` block is not needed
    for the gain. Same gain as the DARE on the whole state, without its ``O(n^3)``.
    Returns ``(K, ok)`` with ``K`` zero on the states the cost does not see.
    """
    n = model.Phi.shape[0]
    c, f, r = CONTROLLED_STATES, FILTER_STATES, register_states(sizes)
    Phi, e0 = model.Phi, model.e0
    A_c, A_cf, F = Phi[jnp.ix_(c, c)], Phi[jnp.ix_(c, f)], Phi[jnp.ix_(f, f)]
    B = model.Gam[c, 0]
    C_c, C_f, C_r = e0[c], e0[f], e0[r]
    sol = solve_dare(A_c, jnp.outer(B, B) / q_delta, jnp.outer(C_c, C_c))
    X = sol.X
    S = q_delta + B @ X @ B
    K_c = (B @ X @ A_c) / S
    Acl = A_c - jnp.outer(B, K_c)

    # Register columns, newest last: X_r[:, j] = Acl' X_r[:, j-1] + C_c C_r[j].
    def column(x, cr):
        x = Acl.T @ x + C_c * cr
        return x, x

    _, X_r = jax.lax.scan(column, jnp.zeros(c.size), C_r)  # (n_reg, 6)
    X_r = X_r.T
    # X_ce A_e, filter columns: X_f F + X_r R_in, where R_in feeds only the register's
    # newest entry from the filters.
    from_reg = jnp.zeros((c.size, f.size))
    if r.size:
        from_reg = jnp.outer(X_r[:, -1], Phi[r[-1], f])
    # Filter block: X_f = Acl' X_f F + Acl' (X A_cf + from_reg) + C_c C_f'  (row-major vec).
    known = X @ A_cf + from_reg
    rhs = Acl.T @ known + jnp.outer(C_c, C_f)
    op = jnp.eye(c.size * f.size) - jnp.kron(Acl.T, F.T)
    X_f = jnp.linalg.solve(op, rhs.reshape(-1)).reshape(c.size, f.size)
    # K_e = S^-1 B' (X A_ce + X_ce A_e), A_e = [[F, 0], [R_in, shift]].
    K_f = B @ (known + X_f @ F) / S
    K = jnp.zeros(n).at[c].set(K_c).at[f].set(K_f)
    if r.size:
        shifted = jnp.concatenate([jnp.zeros((c.size, 1)), X_r[:, :-1]], axis=1)
        K = K.at[r].set(B @ shifted / S)
    return K, sol.ok


def filter_covariance(model: DriverModel, sizes: Sizes, core_cov=None):
    """Steady-state prediction covariance ``P`` of the Kalman filter (§7) on the base-time
    state, by reorganised innovations instead of a DARE on the whole state.

    The more-delayed channel (lag ``r = rel_lag`` behind the other) is what the longer
    lag line is for. Pair each of its measurements with the other channel's measurement
    of the same time instead: that is a filter on the core state alone (plant, lag-1
    copies, register; ``core_states``), whose DARE is the only one solved. At base time
    ``t`` (measurements up to ``t - 1``) it stands at ``t - 1 - r``; ``r`` Riccati steps
    with the less-delayed channel alone then bring it to ``t``, and carry the lag line
    as they go. Same ``P`` as the DARE on the whole state, on every state that the
    measurements or the command see; lag-line slots beyond the measured lag are left
    out (zero), which changes neither. The target subsystem keeps the visual channel's
    time: where that channel is the more delayed one it stands still after the first
    step (it is independent of the rest but for the visual measurements).
    The core DARE itself holds the register only up to the last measured preview point
    (``register_buckets``, ``core_filter``): the entries beyond are the target
    filter's predictions, added exactly afterwards. ``core_cov``, where given, is that
    covariance with its flag (``core_filter``; default: solved at the register that
    holds every preview point): it does not depend on the lag line's length, so models
    that differ only there share it.
    Returns ``(P, ok)``.
    """
    n = model.Phi.shape[0]
    core, target = core_states(sizes), target_states(sizes)
    Phi, prec = model.Phi, model.precision
    Q = model.Gam @ model.Qn @ model.Gam.T
    Q_vehicle = model.Gam[:, :3] @ model.Qn[:3, :3] @ model.Gam[:, :3].T  # no target noise
    if core_cov is None:
        core_cov = core_filter(model, sizes, register_buckets(sizes, 1)[-1])
    Pi_c, ok = core_cov
    Pi = jnp.zeros((n, n)).at[jnp.ix_(core, core)].set(Pi_c)

    # The less-delayed channel's rows (the same in H and H_aligned): the visual ones or
    # the two vestibular ones, whichever channel that is.
    channels = np.arange(sizes.n_prev), np.arange(sizes.n_prev, prec.shape[0])
    in_target = np.zeros(n, bool)
    in_target[target] = True

    def predict(X, hold_target):
        hold = jnp.asarray(in_target) & hold_target
        Y = jnp.where(hold[:, None], X, phi_times(Phi, sizes, X))
        # Phi (Phi X)' = Phi X Phi' for a symmetric X.
        Y = jnp.where(hold[:, None], Y.T, phi_times(Phi, sizes, Y.T))
        return Y + jnp.where(hold_target, Q_vehicle, Q)

    def update_with(rows):
        w = prec[rows]

        def times(X):  # H X for these rows (they read only core states)
            return h_times(model, sizes, X, aligned=True)[rows]

        def update(X):
            # X H'(R + H X H')^-1 H X with R^-1 = diag(w) = X H' (I + w H X H')^-1 w H X:
            # a zero precision is no measurement, and the slope there is the right one
            # (a symmetric factor would need sqrt(w), and lose the slope at w = 0).
            HX = times(X)
            S = jnp.eye(rows.size) + w[:, None] * times(HX.T).T
            X = X - HX.T @ jnp.linalg.solve(S, w[:, None] * HX)
            return 0.5 * (X + X.T)

        return update

    def update(X):
        return jax.lax.cond(model.visual_first, update_with(channels[0]),
                            update_with(channels[1]), X)

    hold_later = ~model.visual_first

    # Rematerialised in the backward pass: otherwise each of the n_long slots keeps its
    # n x n intermediates, taken or not.
    @jax.checkpoint
    def step(X, j):
        X = jax.lax.cond(j < model.rel_lag, lambda x: predict(update(x), hold_later),
                         lambda x: x, X)
        return X, None

    X = predict(Pi, jnp.asarray(False))
    X, _ = jax.lax.scan(step, X, jnp.arange(sizes.n_long))
    return X, ok & jnp.all(jnp.isfinite(X))


def holding(lengths, n_p):
    """Index of the shortest of the register ``lengths`` (ascending) that holds the
    measured entries of a member whose last full preview point is ``n_p`` (``n_p + 3``
    entries: visual row ``n`` reads ``n`` and ``n + 1``), the longest where none does."""
    return jnp.minimum(jnp.sum(jnp.asarray(lengths) < n_p + 3), len(lengths) - 1)


MIN_BUCKET_REGISTER = 48  # registers shorter than this are solved whole


def register_buckets(sizes: Sizes, count: int) -> tuple[int, ...]:
    """Register lengths a core DARE may be cut at, shortest first: ``count`` of them,
    evenly spaced up to the longest that holds every preview point the sizes allow (the
    whole register may be longer, for the LQR's lag); one below ``MIN_BUCKET_REGISTER``.
    Entries beyond a member's measured points are unmeasured predictions of the target
    and follow from the shorter register exactly (``core_filter``), and the DARE's cost
    is cubic in its size: each member takes the shortest length that holds its points
    (``holding``)."""
    top = min(sizes.n_reg, sizes.n_prev + 1)
    if top < MIN_BUCKET_REGISTER:
        return (top,)
    return tuple(sorted({math.ceil(top * i / count) for i in range(1, count + 1)}))


def core_dare_inputs(model: DriverModel, sizes: Sizes, nb: int):
    """``(A, G, L)`` of the core DARE ``X = A' X (I + G X)^-1 A + L L'`` with the
    register cut after ``nb`` entries (the target filter then feeds entry ``nb - 1``):
    ``A = Phi'``, ``G = H' R^-1 H`` on the aligned rows, ``L L' = Gam Qn Gam'``."""
    core = core_states(sizes)
    n_keep = core.size - sizes.n_reg + nb  # plant and lag-1 copies (30), then nb entries
    kept = core[:n_keep]
    Phi = model.Phi[jnp.ix_(kept, kept)]
    if nb < sizes.n_reg:
        Phi = Phi.at[n_keep - 1, FT].set(TARGET_FILTER.C)
    H = model.H_aligned[:, kept]
    G = (H.T * model.precision) @ H
    q = jnp.diag(model.Qn)  # diagonal: Gam Qn Gam' has rank 4, its factor is Gam Qn^1/2
    L = model.Gam[kept] * jnp.where(q > 0, jnp.sqrt(jnp.where(q > 0, q, 1.0)), 0.0)
    return Phi.T, G, L


def core_filter(model: DriverModel, sizes: Sizes, nb: int, nr: int | None = None):
    """Filtered covariance on the core state from a DARE whose register holds only its
    first ``nb`` entries (all the measured ones), and its ``ok`` flag; the register then
    extended to ``nr`` entries (``extend_register``; default the whole, ``sizes.n_reg``)."""
    A, G, L = core_dare_inputs(model, sizes, nb)
    n_keep = A.shape[0]
    sol = solve_dare_factored(A, G, L)
    Pi = jnp.linalg.solve(jnp.eye(n_keep) + sol.X @ G, sol.X)  # filtered at t - 1 - r
    Pi = 0.5 * (Pi + Pi.T)
    return extend_register(model, Pi, nb, sizes.n_reg if nr is None else nr), sol.ok


def extend_register(model: DriverModel, Pi, nb: int, nr: int):
    """``Pi`` on the core state with the register cut at ``nb`` entries, extended to
    ``nr >= nb`` entries.

    With the register cut at ``nb`` its newest entry is fed by the target filter, which
    then runs ``s = nr - nb`` steps behind the longer register's. The entries beyond,
    and the longer register's filter state, are that state propagated ``k`` steps,
    ``C F^k x + sum_i C F^(k-1-i) b w_i``, with target noises ``w_i`` that no
    measurement has seen: ``Pi_nr = T Pi T' + q Psi Psi'``."""
    if nb == nr:
        return Pi
    n_keep = Pi.shape[0]
    n_out = n_keep + nr - nb
    s = nr - nb
    F, b, c = model.Phi[FT, FT], model.Gam[FT, 3], jnp.asarray(TARGET_FILTER.C)

    def power(Fk, _):
        return F @ Fk, Fk

    Fs_last, Fs = jax.lax.scan(power, jnp.eye(4), None, length=s)  # F^k, k < s; F^s
    h = c @ Fs @ b  # h[m] = c F^m b
    k = np.arange(s)
    lag = k[:, None] - 1 - k[None, :]  # entry nb + k, noise i: c F^(k-1-i) b for i < k
    T = jnp.zeros((n_out, n_keep)).at[np.arange(n_keep), np.arange(n_keep)].set(1.0)
    ft = np.arange(FT.start, FT.stop)
    T = T.at[ft].set(0.0).at[np.ix_(ft, ft)].set(Fs_last)
    T = T.at[np.ix_(n_keep + k, ft)].set(c @ Fs)
    Psi = jnp.zeros((n_out, s))
    Psi = Psi.at[n_keep:].set(jnp.where(lag >= 0, h[np.clip(lag, 0, s - 1)], 0.0))
    Psi = Psi.at[ft].set((Fs[::-1] @ b).T)  # F^(s-1-i) b
    q = model.Qn[3, 3]
    return T @ Pi @ T.T + q * Psi @ Psi.T


def driver_gains(model: DriverModel, q_delta, sizes: Sizes, core_cov=None) -> DriverGains:
    """The driver's gains on one trial; ``core_cov`` as in ``filter_covariance``."""
    K, ok_lqr = preview_lqr_gain(model, q_delta, sizes)

    P, ok_kf = filter_covariance(model, sizes, core_cov)
    H_times = partial(h_times, model, sizes)
    M = current_gain(P, model.H, model.precision, H_times)
    A_bar = model.Phi - M @ H_times(model.Phi)  # (I - M H) Phi
    B_bar = model.Gam[:, 0] - M @ H_times(model.Gam[:, :1])[:, 0]

    # s_i = -K Phi^i, i = 0..d_max: the present from base time (filter-then-predict).
    def step(s, _):
        return s @ model.Phi, s

    _, S = jax.lax.scan(step, -K, None, length=sizes.d_max + 1)
    D = model.D
    kappa0 = S[D]
    j = jnp.arange(sizes.d_max)
    kappa = jnp.where(j < D, S[jnp.clip(D - 1 - j, 0, sizes.d_max)] @ model.Gam[:, 0], 0.0)
    return DriverGains(K, M, A_bar, B_bar, kappa0, kappa, ok_lqr & ok_kf)
