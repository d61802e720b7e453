"""Box-Jenkins identification (MODEL.md §10; paper §4.1), MATLAB ``bj`` conventions.

The model, for one output ``y`` and inputs ``u_1 .. u_m``::

    y(k) = sum_i B_i(q)/F_i(q) u_i(k - nk_i) + C(q)/D(q) e(k)

    B_i(q) = b_i0 + b_i1 q^-1 + ... + b_i(nb_i - 1) q^-(nb_i - 1)     (nb_i coefficients)
    F_i(q) = 1 + f_i1 q^-1 + ... + f_i,nf_i q^-nf_i                    (monic)
    C(q)   = 1 + c_1 q^-1 + ... + c_nc q^-nc                          (monic)
    D(q)   = 1 + d_1 q^-1 + ... + d_nd q^-nd                          (monic)

exactly as MATLAB's ``bj(data, [nb nc nd nf nk])``: ``nb`` counts B coefficients and
``B_i`` multiplies ``q^-nk_i, q^-nk_i-1, ...``. The prediction error is
``eps = D/C (y - sum_i B_i/F_i u_i(. - nk_i))``; the estimate minimises ``mean(eps^2)``.

The estimator (numpy/scipy, run once per trial):

1. a consistent start: simplified refined instrumental variables (SRIV, Young) for each
   ``B_i/F_i`` by backfitting over the inputs, then a noise model from the residual by
   Hannan-Rissanen (long AR, then an ARMA regression on the AR innovations);
2. prediction-error refinement by Levenberg-Marquardt with the analytic sensitivity
   filters (``d eps/d theta`` obtained by filtering, see `_Problem.jacobian`), rejecting
   any step that puts a root of an ``F_i``, of ``C`` or of ``D`` on or outside the unit
   circle; ``C`` is reflected into the unit circle at the end (spectrally equivalent);
3. optionally a search of the integer delays ``nk_i`` minimising the same loss.

All filters start from zero state at the first sample; the first ``burn_in`` samples
(by default the largest lag of the structure) only warm the filters up and are left out
of the cost, which handles the initial conditions. The JAX part is `prewhiten_filter`
(``D/C`` applied to a signal), the noise weighting of the later identification
(MODEL.md §10, eq. 13): jit-able, vmap-able and differentiable.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft
import scipy.linalg
from scipy.signal import lfilter

from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW, vaf, window_mask

__all__ = [
    "FORCING_INPUTS",
    "BoxJenkinsModel",
    "fit_box_jenkins",
    "fit_box_jenkins_delays",
    "fit_trial",
    "prewhiten_filter",
]

# The trial's forcing inputs, in the order the MISO model takes them (MODEL.md §4).
FORCING_INPUTS = ("f_t", "f_v", "f_w")

# Levenberg-Marquardt. The damping is relative to the column-normalised Gauss-Newton
# matrix (unit diagonal), so these numbers do not depend on signal scaling.
_LM_MAX_ITER = 100
_LM_LAMBDA0 = 1e-3
_LM_LAMBDA_MIN = 1e-12
_LM_LAMBDA_MAX = 1e8  # a step this short that still does not descend: converged
_LM_LAMBDA_UP = 10.0
_LM_LAMBDA_DOWN = 10.0
# Converged when steps lower the cost by less than this, relative. A cost excess delta
# means parameters ~sqrt(delta N / n_params) standard errors from the optimum: at
# N ~ 1e3-1e4 and 10-40 parameters, 1e-7 leaves them within ~0.01 standard error.
_LM_REL_TOL = 1e-7
# Strict stability: a root of modulus >= this is rejected (steps) or reflected (starts).
_STABILITY_RADIUS = 1.0
# Starting polynomials are kept a hair inside the unit circle so that the first
# Levenberg-Marquardt point is admissible even when a root sits on the circle.
_MAX_START_RADIUS = 1.0 - 1e-6
# Starting values (`_starts`): backfitting rounds of SRIV, then of RIV with a noise model;
# Levenberg-Marquardt runs from the best few of the RIV iterates.
_SRIV_ROUNDS = 4
_RIV_ROUNDS = 8
_N_STARTS = 3
# Long AR of Hannan-Rissanen: order max(floor, factor * (nc + nd)), at most N/_AR_MAX_FRAC.
_AR_ORDER_FLOOR = 20
_AR_ORDER_FACTOR = 4
_AR_MAX_FRAC = 10
# Delay search: after screening every candidate delay of one input by a concentrated
# (B_i only) BJ loss, this many best candidates (and the two neighbours of the current
# delay) get a full prediction-error fit; coordinate passes stop when no delay moves.
_DELAY_FULL_FITS = 3
_DELAY_MAX_PASSES = 6
# Uniform-sampling check in fit_trial (relative to the sample time).
_SAMPLE_TIME_RTOL = 1e-6


# ----------------------------------------------------------------------------------------
# The JAX part: D/C applied to a signal.


def _impulse_response(C: jnp.ndarray, D: jnp.ndarray, n: int) -> jnp.ndarray:
    """First ``n`` samples of the impulse response of ``D(q)/C(q)`` (both monic).

    The first ``max(nc, nd) + 1`` samples come from the direct recurrence; the tail obeys
    the homogeneous recurrence ``h(k) = -sum_j c_j h(k - j)``, i.e. ``h(p + k) = e_1' A^k s``
    with the companion matrix ``A`` of ``C`` and the state ``s = [h(p), .., h(p - nc + 1)]``.
    The rows ``e_1' A^k`` are built by doubling (``R -> [R; R A^m]``), so the response
    costs ``log2(n)`` matrix products instead of ``n`` sequential steps (PERFORMANCE.md
    lever 4) and is exact to rounding: no truncation, the whole record is covered.
    """
    nc, nd = C.shape[0] - 1, D.shape[0] - 1
    p = max(nc, nd)
    dtype = jnp.result_type(C, D, jnp.float64)
    d_pad = jnp.zeros(p + 1, dtype).at[: nd + 1].set(D)
    head = []
    for k in range(min(p + 1, n)):
        acc = d_pad[k]
        for j in range(1, min(k, nc) + 1):
            acc = acc - C[j] * head[k - j]
        head.append(acc)
    head = jnp.stack(head)
    if n <= p + 1 or nc == 0:
        return jnp.concatenate([head, jnp.zeros(max(n - head.shape[0], 0), dtype)])[:n]
    companion = jnp.zeros((nc, nc), dtype).at[0, :].set(-C[1:])
    companion = companion.at[1:, :-1].set(jnp.eye(nc - 1, dtype=dtype))
    state = head[p - jnp.arange(nc)]  # [h(p), h(p-1), .., h(p-nc+1)]
    n_tail = n - p  # samples h(p), h(p+1), ..., h(n-1)
    rows = jnp.eye(nc, dtype=dtype)[:1]  # e_1' A^0
    power = companion
    while rows.shape[0] < n_tail:
        rows = jnp.concatenate([rows, rows @ power], axis=0)
        power = power @ power
    tail = rows[:n_tail] @ state
    return jnp.concatenate([head[:p], tail])


def _prewhiten_fft(C, D, x):
    n = x.shape[-1]
    h = _impulse_response(C, D, n)
    # Linear (not circular) convolution: the FFT length covers 2n - 1 samples.
    n_fft = scipy.fft.next_fast_len(2 * n - 1, real=True)
    spectrum = jnp.fft.rfft(x, n_fft, axis=-1) * jnp.fft.rfft(h, n_fft)
    return jnp.fft.irfft(spectrum, n_fft, axis=-1)[..., :n]


def _prewhiten_scan(C, D, x):
    """Reference: direct-form II transposed recurrence (as ``lfilter``) under ``lax.scan``."""
    p = max(C.shape[0], D.shape[0]) - 1
    dtype = jnp.result_type(C, D, x, jnp.float64)
    c = jnp.zeros(p + 1, dtype).at[: C.shape[0]].set(C)
    d = jnp.zeros(p + 1, dtype).at[: D.shape[0]].set(D)
    batch = x.shape[:-1]
    if p == 0:
        return d[0] * x
    xs = jnp.moveaxis(x, -1, 0)

    def step(z, xk):
        yk = d[0] * xk + z[..., 0]
        z_next = jnp.concatenate([z[..., 1:], jnp.zeros(batch + (1,), dtype)], axis=-1)
        z_next = z_next + d[1:] * xk[..., None] - c[1:] * yk[..., None]
        return z_next, yk

    _, ys = jax.lax.scan(step, jnp.zeros(batch + (p,), dtype), xs)
    return jnp.moveaxis(ys, 0, -1)


@functools.partial(jax.jit, static_argnames="method")
def prewhiten_filter(C, D, x, *, method: str = "fft"):
    """Apply the inverse noise model ``D(q)/C(q)`` to ``x`` along its last axis.

    This is ``scipy.signal.lfilter(D, C, x)``: zero initial state at ``x[..., 0]``, as the
    weighted prediction error of eq. 13 requires (MODEL.md §10: "filters run from k = 0
    with zero state"). ``C`` and ``D`` are monic coefficient vectors (MATLAB order,
    ``[1, c_1, .., c_nc]``); ``x`` is shaped ``(..., N)``. Linear in ``x``, so ``jax.grad``
    and ``vmap`` through it are cheap.

    ``method="fft"`` (default) convolves with the exact length-``N`` impulse response
    (built by doubling, `_impulse_response`) by FFT: a few matrix products and FFTs, no
    sequential loop, and ``C, D`` shared by a population are not re-batched under vmap.
    ``method="scan"`` is the sequential recurrence, kept as a reference.
    """
    C = jnp.asarray(C, jnp.float64)
    D = jnp.asarray(D, jnp.float64)
    x = jnp.asarray(x, jnp.float64)
    if C.ndim != 1 or D.ndim != 1 or C.shape[0] < 1 or D.shape[0] < 1:
        raise ValueError("prewhiten_filter: C and D must be non-empty 1-D coefficient vectors")
    if x.ndim < 1 or x.shape[-1] < 1:
        raise ValueError("prewhiten_filter: x must have at least one sample on its last axis")
    # Normalise to monic so that a caller's leading coefficient is honoured as lfilter does.
    D = D / C[0]
    C = C / C[0]
    if method == "fft":
        return _prewhiten_fft(C, D, x)
    if method == "scan":
        return _prewhiten_scan(C, D, x)
    raise ValueError(f"prewhiten_filter: method must be 'fft' or 'scan', got {method!r}")


# ----------------------------------------------------------------------------------------
# The model.


@dataclasses.dataclass(frozen=True, eq=False)
class BoxJenkinsModel:
    """An identified MISO Box-Jenkins model (MATLAB ``bj`` conventions, module docstring).

    ``B[i]`` has ``nb_i`` coefficients multiplying ``q^-nk[i], q^-nk[i]-1, ..``; ``F[i]``,
    ``C`` and ``D`` are monic ``[1, ...]``. ``loss`` is ``mean(eps^2)`` over the samples the
    cost used (MATLAB's loss function for one output); ``noise_variance`` is the same sum
    divided by ``samples - parameters`` (the unbiased innovation variance).

    A plain frozen record of numpy arrays: the estimator and ``simulate``/``predict`` are
    numpy; `prewhiten` (and the pure `prewhiten_filter`) is the JAX-facing part.
    """

    B: tuple[np.ndarray, ...]
    F: tuple[np.ndarray, ...]
    C: np.ndarray
    D: np.ndarray
    nk: tuple[int, ...]
    noise_variance: float
    loss: float

    def __post_init__(self):
        as_poly = lambda p: np.array(p, dtype=np.float64).reshape(-1)  # noqa: E731
        B = tuple(as_poly(b) for b in self.B)
        F = tuple(as_poly(f) for f in self.F)
        C, D = as_poly(self.C), as_poly(self.D)
        nk = tuple(int(k) for k in self.nk)
        if not (len(B) == len(F) == len(nk) >= 1):
            raise ValueError(
                f"BoxJenkinsModel: B, F and nk need one entry per input, got "
                f"{len(B)}, {len(F)}, {len(nk)}"
            )
        for name, poly in [*(("F", f) for f in F), ("C", C), ("D", D)]:
            if poly.size < 1 or poly[0] != 1.0:
                raise ValueError(f"BoxJenkinsModel: {name} must be monic, got {poly.tolist()}")
        if any(b.size < 1 for b in B):
            raise ValueError("BoxJenkinsModel: every B needs at least one coefficient")
        if any(k < 0 for k in nk):
            raise ValueError(f"BoxJenkinsModel: delays must be >= 0, got {nk}")
        if not all(np.all(np.isfinite(p)) for p in (*B, *F, C, D)):
            raise ValueError("BoxJenkinsModel: coefficients must be finite")
        for arr in (*B, *F, C, D):
            arr.setflags(write=False)  # frozen means frozen: no in-place edits either
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "F", F)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "nk", nk)
        object.__setattr__(self, "noise_variance", float(self.noise_variance))
        object.__setattr__(self, "loss", float(self.loss))

    @property
    def n_inputs(self) -> int:
        return len(self.B)

    def _inputs(self, u) -> np.ndarray:
        U = _as_input_matrix(u)
        if U.shape[1] != self.n_inputs:
            raise ValueError(
                f"the model has {self.n_inputs} input(s), u has {U.shape[1]} column(s)"
            )
        return U

    def simulate(self, u) -> np.ndarray:
        """Deterministic part ``sum_i B_i/F_i u_i(k - nk_i)`` from zero state, shape ``(N,)``."""
        U = self._inputs(u)
        return sum(
            lfilter(b, f, _delay(U[:, i], k))
            for i, (b, f, k) in enumerate(zip(self.B, self.F, self.nk, strict=True))
        )

    def predict(self, y, u) -> np.ndarray:
        """One-step-ahead prediction ``y(k) - eps(k)``, ``eps = D/C (y - simulate(u))``.

        Equivalently ``(1 - D/C) y + (D/C) sum_i B_i/F_i u_i``; every filter starts from
        zero state at the first sample.
        """
        U = self._inputs(u)
        y = _as_signal("y", y)
        if y.shape[0] != U.shape[0]:
            raise ValueError(f"y has {y.shape[0]} samples, u has {U.shape[0]}")
        return y - lfilter(self.D, self.C, y - self.simulate(U))

    def prewhiten(self, x, *, method: str = "fft") -> jnp.ndarray:
        """``D/C`` applied to ``x`` (last axis, zero state): `prewhiten_filter` (JAX)."""
        return prewhiten_filter(jnp.asarray(self.C), jnp.asarray(self.D), x, method=method)

    def to_dict(self) -> dict:
        """JSON-able dict: B, F, C, D (lists), nk, noise_variance, loss."""
        return {
            "B": [b.tolist() for b in self.B],
            "F": [f.tolist() for f in self.F],
            "C": self.C.tolist(),
            "D": self.D.tolist(),
            "nk": list(self.nk),
            "noise_variance": self.noise_variance,
            "loss": self.loss,
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> BoxJenkinsModel:
        """Inverse of `to_dict`."""
        missing = {"B", "F", "C", "D", "nk", "noise_variance", "loss"} - set(data)
        if missing:
            raise ValueError(f"BoxJenkinsModel.from_dict: missing keys {sorted(missing)}")
        return cls(
            B=tuple(data["B"]),
            F=tuple(data["F"]),
            C=data["C"],
            D=data["D"],
            nk=tuple(data["nk"]),
            noise_variance=data["noise_variance"],
            loss=data["loss"],
        )


# ----------------------------------------------------------------------------------------
# Validation helpers.


def _as_signal(name: str, x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or inf")
    return x


def _as_input_matrix(u) -> np.ndarray:
    U = np.asarray(u, dtype=np.float64)
    if U.ndim == 1:
        U = U[:, None]
    if U.ndim != 2 or U.shape[1] < 1:
        raise ValueError(f"u must be shaped (N,) or (N, n_inputs), got {np.shape(u)}")
    if not np.all(np.isfinite(U)):
        raise ValueError("u contains NaN or inf")
    return U


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _orders(name: str, value, n_inputs: int, *, minimum: int) -> tuple[int, ...]:
    """An order given once or per input, as a tuple of ints >= minimum."""
    values = [value] * n_inputs if _is_int(value) else list(value) if _iterable(value) else None
    if values is None or len(values) != n_inputs or not all(_is_int(v) for v in values):
        raise ValueError(f"{name} must be an int or one int per input ({n_inputs}), got {value!r}")
    if any(v < minimum for v in values):
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return tuple(int(v) for v in values)


def _iterable(v) -> bool:
    return isinstance(v, Iterable) and not isinstance(v, (str, bytes, Mapping))


def _delay_candidates(nk, n_inputs: int) -> tuple[tuple[int, ...], ...]:
    """Per-input sorted candidate delays from an int, a range, or one entry per input.

    ``nk=3``: 3 for every input. ``nk=range(0, 30)`` (a ``range``): searched over for every
    input. ``nk=[3, range(0, 30)]``: one entry per input, each an int or an iterable of ints.
    """
    if _is_int(nk):
        entries = [nk] * n_inputs
    elif isinstance(nk, range):
        entries = [nk] * n_inputs
    elif _iterable(nk):
        entries = list(nk)
        if len(entries) != n_inputs:
            raise ValueError(f"nk needs one entry per input ({n_inputs}), got {len(entries)}")
    else:
        raise ValueError(f"nk must be an int, a range or one entry per input, got {nk!r}")
    out = []
    for entry in entries:
        cands = [entry] if _is_int(entry) else list(entry) if _iterable(entry) else None
        if cands is None or not all(_is_int(c) for c in cands):
            raise ValueError(f"each delay must be an int or an iterable of ints, got {entry!r}")
        if not cands:
            raise ValueError("a delay range is empty")
        if min(cands) < 0:
            raise ValueError(f"delays must be >= 0, got {entry!r}")
        out.append(tuple(sorted({int(c) for c in cands})))
    return tuple(out)


# ----------------------------------------------------------------------------------------
# Numerical helpers.


def _delay(x: np.ndarray, k: int) -> np.ndarray:
    """``x(t - k)`` with zeros before the record (zero initial state)."""
    if k == 0:
        return x
    out = np.zeros_like(x)
    if k < x.shape[0]:
        out[k:] = x[:-k]
    return out


def _lagged(x: np.ndarray, lags: Sequence[int], start: int) -> np.ndarray:
    """Columns ``x(t - lag)`` for ``t = start .. N-1`` (zeros before the record)."""
    n = x.shape[0]
    pad = max(max(lags, default=0) - start, 0)
    xp = np.concatenate([np.zeros(pad), x]) if pad else x
    return np.stack([xp[pad + start - lag : pad + n - lag] for lag in lags], axis=1)


def _max_root(poly: np.ndarray) -> float:
    poly = np.trim_zeros(np.asarray(poly), "b")
    if poly.size <= 1:
        return 0.0
    return float(np.max(np.abs(np.roots(poly))))


def _is_stable(poly: np.ndarray) -> bool:
    return _max_root(poly) < _STABILITY_RADIUS


def _reflect(poly: np.ndarray, *, max_radius: float = np.inf) -> tuple[np.ndarray, float]:
    """Reflect roots outside the unit circle to ``1/conj(r)``; cap the radius.

    Returns the monic polynomial of the same degree and the spectral factor
    ``prod |r|^2`` over reflected roots, by which ``|P(e^jw)|^2`` was divided: ``P/P'``
    is all-pass with that gain, so a reflected ``C`` keeps the noise spectrum when the
    innovation variance is multiplied by it.
    """
    poly = np.asarray(poly, dtype=np.float64)
    if poly.size <= 1 or _max_root(poly) < min(1.0, max_radius):
        return poly, 1.0
    roots = np.roots(poly)
    gain = 1.0
    out = []
    for r in roots:
        mag = abs(r)
        if mag > 1.0:
            gain *= mag**2
            r = r / mag**2  # 1/conj(r) = r / |r|^2
            mag = 1.0 / mag
        if mag > max_radius:
            r = r * (max_radius / mag)
        out.append(r)
    new = np.real(np.poly(out))
    return np.concatenate([new, np.zeros(poly.size - new.size)]), gain


def _ls(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(A, b, rcond=None)[0]


@dataclasses.dataclass(frozen=True)
class _Structure:
    nb: tuple[int, ...]
    nf: tuple[int, ...]
    nc: int
    nd: int

    @property
    def n_params(self) -> int:
        return sum(self.nb) + sum(self.nf) + self.nc + self.nd

    def max_lag(self, nk: Sequence[int]) -> int:
        lags = [b + k - 1 for b, k in zip(self.nb, nk, strict=True)]
        return max(*lags, *self.nf, self.nc, self.nd)


class _Problem:
    """Prediction-error problem at fixed delays: residuals and their sensitivities."""

    def __init__(self, y, U, structure: _Structure, nk, burn_in: int):
        self.y, self.U, self.s, self.nk, self.burn_in = y, U, structure, tuple(nk), burn_in
        self.us = [_delay(U[:, i], k) for i, k in enumerate(self.nk)]  # u_i(t - nk_i)

    def pack(self, B, F, C, D) -> np.ndarray:
        parts = []
        for b, f in zip(B, F, strict=True):
            parts += [b, f[1:]]
        return np.concatenate([*parts, C[1:], D[1:]])

    def unpack(self, theta):
        B, F, pos = [], [], 0
        for nb, nf in zip(self.s.nb, self.s.nf, strict=True):
            B.append(theta[pos : pos + nb])
            F.append(np.concatenate([[1.0], theta[pos + nb : pos + nb + nf]]))
            pos += nb + nf
        C = np.concatenate([[1.0], theta[pos : pos + self.s.nc]])
        D = np.concatenate([[1.0], theta[pos + self.s.nc :]])
        return B, F, C, D

    def admissible(self, theta) -> bool:
        _, F, C, D = self.unpack(theta)
        return all(_is_stable(p) for p in (*F, C, D))

    def residuals(self, theta):
        """``eps = D/C v``, ``v = y - sum_i w_i``, ``w_i = B_i/F_i u_i(. - nk_i)``."""
        B, F, C, D = self.unpack(theta)
        w = [lfilter(b, f, us) for b, f, us in zip(B, F, self.us, strict=True)]
        v = self.y - sum(w)
        return lfilter(D, C, v), w, v

    def cost(self, eps) -> float:
        e = eps[self.burn_in :]
        return float(e @ e)

    def _blocks(self, theta, eps, w, v):
        """The sensitivity signals: ``(signal, first lag, number of coefficients)`` per
        polynomial, in the order of ``theta``. From ``F_i w_i = B_i u_i``, ``C eps = D v``:
        ``d eps/d b_ij = -D/(C F_i) u_i(t - nk_i - j)``,
        ``d eps/d f_ij = +D/(C F_i) w_i(t - j)``,
        ``d eps/d c_j = -1/C eps(t - j)``, ``d eps/d d_j = +1/C v(t - j)``:
        every column of one block is a shift of one filtered signal."""
        _, F, C, D = self.unpack(theta)
        blocks = []
        for nb, nf, f, us, wi in zip(self.s.nb, self.s.nf, F, self.us, w, strict=True):
            g = lfilter(D, np.convolve(C, f), np.stack([us, wi]), axis=-1)
            blocks += [(-g[0], 0, nb), (g[1], 1, nf)]
        sens = lfilter([1.0], C, np.stack([eps, v]), axis=-1)
        return blocks + [(-sens[0], 1, self.s.nc), (sens[1], 1, self.s.nd)]

    def jacobian(self, theta, eps, w, v) -> np.ndarray:
        """``d eps / d a`` on the cost samples, ``theta = basis @ a`` (`basis`).

        The coordinates ``a`` expand each polynomial's free part in the difference basis
        ``q^-(first + L - 1 - j) (1 - q^-1)^j``, j = 0..L-1 (the delta-operator form): at
        a high sampling rate the roots crowd near z = 1 and the plain-coefficient
        Jacobian has a condition number ~1e11 (driver-like data at 100 Hz), beyond what
        normal equations resolve, while in this basis it is ~1e4-1e5. A column is the
        block's signal differenced ``j`` times (zero initial state) and shifted.
        """
        n, t0 = self.y.shape[0], self.burn_in
        J = np.empty((n - t0, self.s.n_params))
        col = 0
        for sig, first, count in self._blocks(theta, eps, w, v):
            diffs = [sig]
            for _ in range(count - 1):
                diffs.append(np.diff(diffs[-1], prepend=0.0))
            max_lag = first + count - 1
            pad = max(max_lag - t0, 0)
            for j in range(count):
                d = np.concatenate([np.zeros(pad), diffs[j]]) if pad else diffs[j]
                lag = first + count - 1 - j
                J[:, col] = d[pad + t0 - lag : pad + n - lag]
                col += 1
        return J

    @functools.cached_property
    def basis(self) -> np.ndarray:
        """Block-diagonal map from difference-basis coordinates to coefficients."""
        sizes = [k for nb, nf in zip(self.s.nb, self.s.nf, strict=True) for k in (nb, nf)]
        T = np.zeros((self.s.n_params, self.s.n_params))
        pos = 0
        for size in [*sizes, self.s.nc, self.s.nd]:
            for j in range(size):
                for r in range(j + 1):
                    T[pos + size - 1 - j + r, pos + j] = math.comb(j, r) * (-1) ** r
            pos += size
        return T


def _levenberg_marquardt(problem: _Problem, theta: np.ndarray, max_iter: int = _LM_MAX_ITER):
    """Minimise ``sum eps^2`` from an admissible ``theta``; inadmissible steps are rejected.

    The Gauss-Newton matrix is column-normalised and solved by a symmetric eigen-
    decomposition, so one factorisation serves every damping tried in an iteration
    (an SVD of the Jacobian costs ~100x more here, for accuracy the cost check makes
    unnecessary). Stops when two successive accepted steps each lower the cost by less
    than ``_LM_REL_TOL`` (relative), or when no damping gives a descent step.
    """
    eps, w, v = problem.residuals(theta)
    cost = problem.cost(eps)
    lam = _LM_LAMBDA0
    small_steps = 0
    for _ in range(max_iter):
        J = problem.jacobian(theta, eps, w, v)
        e = eps[problem.burn_in :]
        scale = np.sqrt(np.einsum("ij,ij->j", J, J))
        scale[scale == 0.0] = 1.0
        Js = J / scale
        evals, evecs = np.linalg.eigh(Js.T @ Js)
        evals = np.maximum(evals, 0.0)
        g = evecs.T @ (Js.T @ e)
        accepted = False
        while lam <= _LM_LAMBDA_MAX:
            trial = theta - problem.basis @ ((evecs @ (g / (evals + lam))) / scale)
            if problem.admissible(trial):
                eps_t, w_t, v_t = problem.residuals(trial)
                cost_t = problem.cost(eps_t)
                if cost_t < cost:
                    accepted = True
                    break
            lam *= _LM_LAMBDA_UP
        if not accepted:
            break
        small_steps = small_steps + 1 if cost - cost_t <= _LM_REL_TOL * cost else 0
        theta, eps, w, v, cost = trial, eps_t, w_t, v_t, cost_t
        lam = max(lam / _LM_LAMBDA_DOWN, _LM_LAMBDA_MIN)
        if small_steps >= 2:
            break
    return theta, cost


# ----------------------------------------------------------------------------------------
# Starting values.


def _riv_step(partial, us, w, F, C, D, nb, nf, start):
    """One refined instrumental-variable step (Young's RIV) for ``partial = B/F us + noise``.

    Regressors and instruments are prefiltered by ``D/(C F)``, the current inverse noise
    model times ``1/F``; the instruments take the noise-free auxiliary output ``w`` in
    place of the output. With ``C = D = 1`` this is SRIV. ``w=None`` (no auxiliary model
    yet) uses delayed inputs as instruments (basic IV): consistent whatever the noise
    colour, where least squares would fit the noise dynamics. Returns ``B`` and a
    stabilised ``F``. ``us`` is already delayed by ``nk``.
    """
    b_lags = range(nb)
    if nf == 0:
        uf, yf = lfilter(D, C, np.stack([us, partial]), axis=-1)
        return _ls(_lagged(uf, b_lags, start), yf[start:]), np.ones(1)
    sig = np.stack([partial, us] if w is None else [partial, us, w])
    filtered = lfilter(D, np.convolve(C, F), sig, axis=-1)
    yf, uf = filtered[0], filtered[1]
    phi = np.concatenate([-_lagged(yf, range(1, nf + 1), start), _lagged(uf, b_lags, start)], 1)
    if w is None:
        zeta = np.concatenate([_lagged(uf, range(nb, nb + nf), start), phi[:, nf:]], 1)
    else:
        zeta = np.concatenate([-_lagged(filtered[2], range(1, nf + 1), start), phi[:, nf:]], 1)
    theta = _ls(zeta.T @ phi, zeta.T @ yf[start:])
    F_new = _reflect(np.concatenate([[1.0], theta[:nf]]), max_radius=_MAX_START_RADIUS)[0]
    return theta[nf:], F_new


def _noise_start(v, nc, nd, start):
    """Hannan-Rissanen ARMA start of ``D v = C e`` from the deterministic residual ``v``."""
    one = np.ones(1)
    if nc == 0 and nd == 0:
        return one, one
    n_eff = v.shape[0] - start
    if nc == 0:
        d = _ls(-_lagged(v, range(1, nd + 1), start), v[start:])
        return one, _reflect(np.r_[1.0, d], max_radius=_MAX_START_RADIUS)[0]
    order = max(_AR_ORDER_FLOOR, _AR_ORDER_FACTOR * (nc + nd))
    order = max(min(order, n_eff // _AR_MAX_FRAC), nc + nd)
    a = _ls(-_lagged(v, range(1, order + 1), start), v[start:])
    e_hat = lfilter(np.r_[1.0, a], [1.0], v)  # innovations of the long AR
    s2 = start + order  # the AR innovations are reliable from here on
    regs = [_lagged(e_hat, range(1, nc + 1), s2)]
    if nd:
        regs.insert(0, -_lagged(v, range(1, nd + 1), s2))
    theta = _ls(np.concatenate(regs, axis=1), v[s2:] - e_hat[s2:])
    D = np.r_[1.0, theta[:nd]]
    C = np.r_[1.0, theta[nd:]]
    return (
        _reflect(C, max_radius=_MAX_START_RADIUS)[0],
        _reflect(D, max_radius=_MAX_START_RADIUS)[0],
    )


def _starts(problem: _Problem) -> list[np.ndarray]:
    """Consistent starting points, best (lowest BJ cost) first.

    SRIV rounds (``C = D = 1``) by backfitting over the inputs give ``B_i/F_i``; then
    RIV rounds alternate a Hannan-Rissanen noise model fitted to the deterministic
    residual with an RIV step per input prefiltered by it. The prefilter weights the
    frequencies the BJ criterion weights: without it (SRIV alone) a driver-like record,
    whose noise shares the low band of the inputs, spends F/B degrees of freedom on
    near-cancelling pole-zero pairs at z ~ 1 that prediction-error refinement cannot
    undo. RIV iterates are not monotone in the BJ cost, so every round is a candidate.
    """
    s, y = problem.s, problem.y
    m, t0 = problem.U.shape[1], problem.burn_in
    B = [np.zeros(nb) for nb in s.nb]
    F = [np.ones(1 + nf) for nf in s.nf]
    w = [np.zeros_like(y) for _ in range(m)]
    one = np.ones(1)
    C, D = one, one
    candidates = []
    for r in range(_SRIV_ROUNDS + _RIV_ROUNDS + 1):
        if r >= _SRIV_ROUNDS:
            C, D = _noise_start(y - sum(w), s.nc, s.nd, t0)
            theta = problem.pack(B, F, C, D)
            if problem.admissible(theta):
                candidates.append((problem.cost(problem.residuals(theta)[0]), theta))
        if r == _SRIV_ROUNDS + _RIV_ROUNDS:
            break
        for i in range(m):
            partial = y - (sum(w) - w[i])
            aux = w[i] if np.any(B[i]) else None
            B[i], F[i] = _riv_step(partial, problem.us[i], aux, F[i], C, D, s.nb[i], s.nf[i], t0)
            w[i] = lfilter(B[i], F[i], problem.us[i])
    candidates.sort(key=lambda c: c[0])
    return [theta for _, theta in candidates]


# ----------------------------------------------------------------------------------------
# Fitting.


@dataclasses.dataclass(frozen=True)
class _Fit:
    nk: tuple[int, ...]
    theta: np.ndarray
    cost: float
    problem: _Problem


def _fit_fixed(y, U, s: _Structure, nk, burn_in, theta0=None, max_iter=_LM_MAX_ITER) -> _Fit:
    """Prediction-error fit at fixed delays: Levenberg-Marquardt from ``theta0`` if given
    (a warm start), else from the best few `_starts`, keeping the lowest cost."""
    problem = _Problem(y, U, s, nk, burn_in)
    if theta0 is not None and problem.admissible(theta0):
        starts = [theta0]
    else:
        starts = _starts(problem)[:_N_STARTS]
    best = None
    for start in starts:
        theta, cost = _levenberg_marquardt(problem, start, max_iter)
        if best is None or cost < best[1]:
            best = (theta, cost)
    return _Fit(tuple(nk), best[0], best[1], problem)


def _finish(fit: _Fit) -> BoxJenkinsModel:
    """Reflect C into the unit circle (spectrally equivalent) and report the loss."""
    problem = fit.problem
    B, F, C, D = problem.unpack(fit.theta)
    C_min, _ = _reflect(C)
    theta, cost = fit.theta, fit.cost
    if C_min is not C:
        # Rejected steps keep C inside already; this only guards a start left on the circle.
        theta = problem.pack(B, F, C_min, D)
        cost = problem.cost(problem.residuals(theta)[0])
        B, F, C, D = problem.unpack(theta)
    n_cost = problem.y.shape[0] - problem.burn_in
    return BoxJenkinsModel(
        B=tuple(B),
        F=tuple(F),
        C=C,
        D=D,
        nk=fit.nk,
        noise_variance=cost / (n_cost - problem.s.n_params),
        loss=cost / n_cost,
    )


def _screen_delays(fit: _Fit, i: int, candidates: Sequence[int]):
    """Cheap BJ cost of each candidate delay of input ``i``.

    ``C, D`` and the other inputs are held at ``fit``; ``B_i, F_i`` are re-estimated at
    the candidate delay by one RIV step prefiltered by the current model (linear, so no
    local minima), and the BJ cost is evaluated there. Returns the costs and the
    ``(B_i, F_i)`` of each candidate, as warm starts for the full fits.
    """
    problem = fit.problem
    B, F, C, D = problem.unpack(fit.theta)
    t0, nb, nf = problem.burn_in, problem.s.nb[i], problem.s.nf[i]
    w = [lfilter(b, f, us) for b, f, us in zip(B, F, problem.us, strict=True)]
    partial = problem.y - (sum(w) - w[i])
    costs, params = [], []
    for k in candidates:
        us = _delay(problem.U[:, i], k)
        b, f = _riv_step(partial, us, w[i], F[i], C, D, nb, nf, t0)
        eps = lfilter(D, C, partial - lfilter(b, f, us))[t0:]
        costs.append(float(eps @ eps))
        params.append((b, f))
    return np.array(costs), params


def _arx_delays(y, U, s: _Structure, candidates, burn_in) -> list[int]:
    """Initial delays: coordinate search of an ARX(max nf, nb) loss (as MATLAB delayest).

    For input ``i`` the other regressors are projected out once (QR), so each candidate
    delay costs one ``nb``-column least-squares problem.
    """
    m = U.shape[1]
    na = max(max(s.nf), 1)
    ylags = -_lagged(y, range(1, na + 1), burn_in)
    target = y[burn_in:]
    nk = [c[len(c) // 2] for c in candidates]
    for _ in range(2):
        for i in range(m):
            cands = candidates[i]
            if len(cands) == 1:
                continue
            others = [_lagged(U[:, j], range(nk[j], nk[j] + s.nb[j]), burn_in) for j in range(m)]
            Q = scipy.linalg.qr(
                np.concatenate([ylags, *(others[j] for j in range(m) if j != i)], axis=1),
                mode="economic",
                check_finite=False,
            )[0]
            r = target - Q @ (Q.T @ target)
            lags = _lagged(U[:, i], range(cands[0], cands[-1] + s.nb[i]), burn_in)
            lags = lags - Q @ (Q.T @ lags)
            costs = []
            for k in cands:
                X = lags[:, k - cands[0] : k - cands[0] + s.nb[i]]
                res = r - X @ _ls(X, r)
                costs.append(float(res @ res))
            nk[i] = cands[int(np.argmin(costs))]
    return nk


def _search_delays(y, U, s: _Structure, candidates, burn_in) -> _Fit:
    """Coordinate search over inputs of the BJ loss in the integer delays.

    Start: ARX screening (`_arx_delays`) and a full fit there. Each step screens every
    candidate delay of one input (`_screen_delays`), runs warm-started prediction-error
    fits of the best few and of the two neighbours of the current delay, and moves to
    the best full fit; passes stop when no delay moves. Every loss compared uses the same
    cost samples (``burn_in`` covers the longest lag of the whole range), so all fits
    are scored by one criterion.
    """
    m = U.shape[1]
    nk = tuple(_arx_delays(y, U, s, candidates, burn_in))
    fits = {nk: _fit_fixed(y, U, s, nk, burn_in)}
    current = fits[nk]
    for _ in range(_DELAY_MAX_PASSES):
        moved = False
        for i in range(m):
            cands = candidates[i]
            if len(cands) == 1:
                continue
            costs, params = _screen_delays(current, i, cands)
            order = list(np.argsort(costs, kind="stable")[:_DELAY_FULL_FITS])
            here = cands.index(current.nk[i])
            order += [j for j in (here - 1, here + 1) if 0 <= j < len(cands)]
            B, F, C, D = current.problem.unpack(current.theta)
            for j in dict.fromkeys(order):
                trial_nk = current.nk[:i] + (cands[j],) + current.nk[i + 1 :]
                if trial_nk in fits:
                    continue
                B_try, F_try = list(B), list(F)
                B_try[i], F_try[i] = params[j]
                theta0 = current.problem.pack(B_try, F_try, C, D)
                fits[trial_nk] = _fit_fixed(y, U, s, trial_nk, burn_in, theta0)
            others = current.nk[:i] + current.nk[i + 1 :]
            best = min(
                (f for t, f in fits.items() if t[:i] + t[i + 1 :] == others),
                key=lambda f: f.cost,
            )
            if best.cost < current.cost:
                current, moved = best, True
        if not moved:
            break
    # Fresh starts at the chosen delays guard against a warm start that settled in a
    # poorer local minimum of the parameters.
    fresh = _fit_fixed(y, U, s, current.nk, burn_in)
    return fresh if fresh.cost < current.cost else current


def fit_box_jenkins(
    y,
    u,
    *,
    nb: int | Sequence[int],
    nc: int,
    nd: int,
    nf: int | Sequence[int],
    nk: int | range | Sequence[int | Iterable[int]],
    burn_in: int | None = None,
) -> BoxJenkinsModel:
    """Fit ``y = sum_i B_i/F_i u_i(k - nk_i) + C/D e`` by prediction error (MATLAB ``bj``).

    Parameters follow ``bj(data, [nb nc nd nf nk])`` (MODEL.md §10, paper §4.1):
    ``nb`` (>= 1) B coefficients, ``nf``, ``nc``, ``nd`` (>= 0) orders of the monic
    F, C, D, delays ``nk`` (>= 0). ``nb, nf`` are an int or one per input. ``nk`` is an
    int or one entry per input; a ``range`` (for all inputs) or an iterable entry (for
    one input) is a set of candidate delays, searched to minimise the loss (see
    `fit_box_jenkins_delays`). ``u`` is ``(N,)`` or ``(N, n_inputs)``.

    ``burn_in``: leading samples left out of the cost; they only warm up the filters,
    which all start from zero state. Default: the longest lag of the structure (over
    the whole delay range when searching). A caller with a prehistory (e.g. `fit_trial`)
    passes its length so the cost covers exactly the window it wants.

    Raises ValueError for non-finite data, mismatched lengths, an identically zero
    input or output, invalid orders, or a record too short for the orders.
    """
    y = _as_signal("y", y)
    U = _as_input_matrix(u)
    n, m = U.shape
    if y.shape[0] != n:
        raise ValueError(f"y has {y.shape[0]} samples, u has {n}")
    s = _Structure(
        nb=_orders("nb", nb, m, minimum=1),
        nf=_orders("nf", nf, m, minimum=0),
        nc=_orders("nc", nc, 1, minimum=0)[0],
        nd=_orders("nd", nd, 1, minimum=0)[0],
    )
    candidates = _delay_candidates(nk, m)
    zero = [i for i in range(m) if not np.any(U[:, i])]
    if zero:
        raise ValueError(f"input column(s) {zero} are identically zero: drop them from u")
    if not np.any(y):
        raise ValueError("y is identically zero")
    longest = s.max_lag([c[-1] for c in candidates])
    if burn_in is None:
        burn_in = longest
    elif not _is_int(burn_in) or burn_in < 0:
        raise ValueError(f"burn_in must be an int >= 0, got {burn_in!r}")
    n_cost = n - burn_in
    # Delays beyond the record leave an input unseen; and the cost needs more samples
    # than parameters (at least twice as many) for a meaningful fit.
    if longest >= n or n_cost < 2 * s.n_params + 1:
        raise ValueError(
            f"record too short: {n} samples ({n_cost} in the cost) for {s.n_params} "
            f"parameters and lags up to {longest}"
        )
    if all(len(c) == 1 for c in candidates):
        fit = _fit_fixed(y, U, s, [c[0] for c in candidates], burn_in)
    else:
        fit = _search_delays(y, U, s, candidates, burn_in)
    return _finish(fit)


def fit_box_jenkins_delays(
    y,
    u,
    *,
    nb: int | Sequence[int],
    nc: int,
    nd: int,
    nf: int | Sequence[int],
    nk_range: range | Sequence[Iterable[int]],
    burn_in: int | None = None,
) -> BoxJenkinsModel:
    """`fit_box_jenkins` with the delays searched: ``nk_range`` is one range for every
    input or one iterable of candidate delays per input. The returned ``nk`` minimise
    the BJ loss by a warm-started coordinate search over inputs (`_search_delays`), the
    role the genetic algorithm plays in the paper (§4.1)."""
    if _is_int(nk_range):
        raise ValueError("nk_range must be a range or one iterable of delays per input")
    if not isinstance(nk_range, range) and _iterable(nk_range):
        nk_range = [list(r) if _iterable(r) else r for r in nk_range]
        if any(_is_int(r) for r in nk_range):
            raise ValueError("nk_range entries must be iterables of delays (use [d] for a fixed d)")
    return fit_box_jenkins(y, u, nb=nb, nc=nc, nd=nd, nf=nf, nk=nk_range, burn_in=burn_in)


# ----------------------------------------------------------------------------------------
# The driver experiment.


def fit_trial(
    t,
    delta,
    forcing: Mapping[str, np.ndarray],
    *,
    order: int = 5,
    nk_range: range = range(0, 40),
) -> tuple[BoxJenkinsModel, dict]:
    """Box-Jenkins fit of one trial (paper §4.1, MODEL.md §10), orders ``order``.

    ``delta`` (steering angle) is modelled from the trial's non-zero forcing inputs among
    ``f_t, f_v, f_w`` (in that order; missing or identically zero ones are left out, other
    keys ignored) with ``nb = nf = nc = nd = order`` and each delay searched over
    ``nk_range`` (samples).

    The cost covers the identification window ``ID_WINDOW`` (15-90 s) only. The samples
    before it are passed as a prehistory that merely warms up the filters (``burn_in``),
    so neither the delays nor the slow deterministic dynamics see an artificial start at
    15 s; nothing after 90 s is used.

    VAF (eq. 14) is of the simulated deterministic part ``sum_i B_i/F_i f_i``. It is
    simulated over the whole record from zero state (like the parametric model's
    ``delta_sim``, MODEL.md §8) and then windowed: starting the simulation at a window's
    first sample would instead charge the model for a start-up transient the
    experiment does not have. ``vaf_val`` (VAL_WINDOW, 90-115 s) is ``None`` when the
    record does not reach that window.

    Returns the model and a JSON-able summary
    ``{inputs, nk, vaf_id, vaf_val, loss, noise_variance}``.
    """
    t = _as_signal("t", t)
    delta = _as_signal("delta", delta)
    if t.shape[0] != delta.shape[0]:
        raise ValueError(f"t has {t.shape[0]} samples, delta has {delta.shape[0]}")
    if t.shape[0] < 2:
        raise ValueError("fit_trial: the record needs at least two samples")
    dt = np.diff(t)
    if dt[0] <= 0 or not np.allclose(dt, dt[0], rtol=_SAMPLE_TIME_RTOL, atol=0.0):
        raise ValueError("fit_trial: t must be increasing and uniformly sampled")
    if not _is_int(order) or order < 1:
        raise ValueError(f"fit_trial: order must be an int >= 1, got {order!r}")
    if not isinstance(forcing, Mapping):
        raise ValueError("fit_trial: forcing must be a dict of named input signals")
    names, columns = [], []
    for name in FORCING_INPUTS:
        if name not in forcing:
            continue
        sig = _as_signal(name, forcing[name])
        if sig.shape[0] != t.shape[0]:
            raise ValueError(f"{name} has {sig.shape[0]} samples, t has {t.shape[0]}")
        if np.any(sig):
            names.append(name)
            columns.append(sig)
    if not columns:
        raise ValueError(f"fit_trial: no non-zero forcing input among {FORCING_INPUTS}")
    U = np.stack(columns, axis=1)
    id_mask = window_mask(t, ID_WINDOW)
    if not np.any(id_mask):
        raise ValueError(f"fit_trial: the record does not cover the identification window {ID_WINDOW}")
    id_idx = np.flatnonzero(id_mask)
    start, stop = int(id_idx[0]), int(id_idx[-1]) + 1
    structure = _Structure((order,) * len(names), (order,) * len(names), order, order)
    burn_in = max(start, structure.max_lag([max(nk_range, default=0)] * len(names)))
    model = fit_box_jenkins_delays(
        delta[:stop],
        U[:stop],
        nb=order,
        nc=order,
        nd=order,
        nf=order,
        nk_range=nk_range,
        burn_in=burn_in,
    )
    sim = model.simulate(U)
    val_mask = window_mask(t, VAL_WINDOW)
    summary = {
        "inputs": names,
        "nk": list(model.nk),
        "vaf_id": vaf(delta[id_mask], sim[id_mask]),
        "vaf_val": vaf(delta[val_mask], sim[val_mask]) if np.any(val_mask) else None,
        "loss": model.loss,
        "noise_variance": model.noise_variance,
    }
    return model, summary
