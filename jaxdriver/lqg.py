"""The LQG driver (MODEL.md §7, eqs. 2-5): LQR gain, steady-state current-estimator
Kalman gain, and the prediction from base time to the present."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdriver.plant import DriverModel, Sizes, lqr_states
from jaxdriver.riccati import kalman_gain, lqr_gain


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


def driver_gains(model: DriverModel, q_delta, sizes: Sizes) -> DriverGains:
    n = model.Phi.shape[0]
    # LQR (eq. 2, q_e = 1) on the states upstream of the cost; zero gain elsewhere.
    idx = lqr_states(sizes)
    Phi_s = model.Phi[jnp.ix_(idx, idx)]
    B_s = model.Gam[idx, :1]
    e0 = model.e0[idx]
    K_s, ok_lqr = lqr_gain(Phi_s, B_s, jnp.outer(e0, e0), jnp.reshape(q_delta, (1, 1)))
    K = jnp.zeros(n).at[idx].set(K_s[0])

    M, _, ok_kf = kalman_gain(model.Phi, model.Gam, model.Qn, model.H, model.precision)
    IMH = jnp.eye(n) - M @ model.H
    A_bar = IMH @ model.Phi
    B_bar = IMH @ model.Gam[:, 0]

    # s_i = -K Phi^i, i = 0..d_max: the present from base time (filter-then-predict).
    def step(s, _):
        return s @ model.Phi, s

    _, S = jax.lax.scan(step, -K, None, length=sizes.d_max + 1)
    D = model.D
    kappa0 = S[D]
    j = jnp.arange(sizes.d_max)
    kappa = jnp.where(j < D, S[jnp.clip(D - 1 - j, 0, sizes.d_max)] @ model.Gam[:, 0], 0.0)
    return DriverGains(K, M, A_bar, B_bar, kappa0, kappa, ok_lqr & ok_kf)
