"""Forcing functions (MODEL.md §4, eqs. 9-11): filters, exact ZOH discretisation,
generation from a PRNG key.

    H_ft = (s/(s+0.1))^2 (2/(s+2))^2
    H_fv = (3/(s+3))^2 s H_ft
    H_fw = (3/(s+3))^2 (s^2/U) H_ft
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdriver.experiment import T_REF, TrialSpec

HIGH_PASS = 0.1  # rad/s, target high-pass corner (eq. 9)
TARGET_LOW_PASS = 2.0  # rad/s (eq. 9)
DISTURBANCE_LOW_PASS = 3.0  # rad/s (eqs. 10-11)


class StateSpace(NamedTuple):
    A: jnp.ndarray
    B: jnp.ndarray  # (n,) single input
    C: jnp.ndarray  # (n,) single output, strictly proper


def _companion(num: np.ndarray, den: np.ndarray) -> StateSpace:
    """Controllable canonical form of a strictly proper SISO transfer function."""
    den = np.asarray(den, float)
    num = np.asarray(num, float) / den[0]
    den = den / den[0]
    n = len(den) - 1
    num = np.concatenate([np.zeros(n - len(num)), num])  # pad to degree n-1
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -den[1:][::-1]
    B = np.zeros(n)
    B[-1] = 1.0
    C = num[::-1].copy()  # C[i] multiplies s^i
    return StateSpace(A, B, C)  # numpy: importing starts no JAX backend


def _poly(*factors) -> np.ndarray:
    p = np.array([1.0])
    for f in factors:
        p = np.polymul(p, f)
    return p


_DEN_T = _poly([1, HIGH_PASS], [1, HIGH_PASS], [1, TARGET_LOW_PASS], [1, TARGET_LOW_PASS])
_NUM_T = TARGET_LOW_PASS**2 * np.array([1.0, 0.0, 0.0])  # 4 s^2
_DEN_D = _poly(_DEN_T, [1, DISTURBANCE_LOW_PASS], [1, DISTURBANCE_LOW_PASS])
_NUM_V = DISTURBANCE_LOW_PASS**2 * np.polymul(_NUM_T, [1.0, 0.0])  # 9 * 4 s^3
_NUM_W = DISTURBANCE_LOW_PASS**2 * np.polymul(_NUM_T, [1.0, 0.0, 0.0])  # 9 * 4 s^4 (/U)

TARGET_FILTER = _companion(_NUM_T, _DEN_T)
LATERAL_FILTER = _companion(_NUM_V, _DEN_D)
_YAW_FILTER_U1 = _companion(_NUM_W, _DEN_D)


def yaw_filter(U) -> StateSpace:
    """``H_fw`` for speed ``U`` (the 1/U scales the output)."""
    f = _YAW_FILTER_U1
    return StateSpace(f.A, f.B, f.C / U)


def zoh(A, B, Ts):
    """Exact zero-order-hold discretisation: ``expm([[A, B], [0, 0]] Ts)``."""
    n, m = B.shape
    M = jnp.zeros((n + m, n + m), A.dtype).at[:n, :n].set(A).at[:n, n:].set(B)
    E = jax.scipy.linalg.expm(M * Ts)
    return E[:n, :n], E[:n, n:]


class Forcing(NamedTuple):
    """Sampled forcing signals of one trial, each shaped ``(N,)``."""

    f_t: jnp.ndarray
    f_v: jnp.ndarray
    f_v_dot: jnp.ndarray
    f_w: jnp.ndarray


def _filter_noise(ss: StateSpace, noise, Ts, with_derivative=False):
    Ad, Bd = zoh(ss.A, ss.B[:, None], Ts)
    Bd = Bd[:, 0]

    def step(x, w):
        return Ad @ x + Bd * w, x

    _, xs = jax.lax.scan(step, jnp.zeros(ss.A.shape[0]), noise)
    y = xs @ ss.C
    dy = xs @ (ss.C @ ss.A) if with_derivative else None  # d/dt of a relative-degree>=2 output
    return y, dy


def generate_forcing(key, spec: TrialSpec, n_samples: int, Ts: float) -> Forcing:
    """Draw one trial's forcing functions (§3.1): white noise of per-sample std
    ``W sqrt(T_REF/Ts)``, held over each sample, through the exact ZOH filters."""
    kt, kv, kw = jax.random.split(key, 3)
    scale = jnp.sqrt(T_REF / Ts)

    def noise(k, amp):
        return amp * scale * jax.random.normal(k, (n_samples,), jnp.float64)

    f_t, _ = _filter_noise(TARGET_FILTER, noise(kt, spec.W_t), Ts)
    f_v, f_v_dot = _filter_noise(LATERAL_FILTER, noise(kv, spec.W_v), Ts, with_derivative=True)
    f_w, _ = _filter_noise(yaw_filter(spec.vehicle.U), noise(kw, spec.W_w), Ts)
    return Forcing(f_t, f_v, f_v_dot, f_w)


def central_difference(x, Ts):
    """Derivative by central differences (one-sided at the ends), for ``f_v'`` when a
    trial file does not record it (MODEL.md §4)."""
    return jnp.gradient(jnp.asarray(x), Ts)
