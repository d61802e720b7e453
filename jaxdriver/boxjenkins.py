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

1. consistent starts (`_starts`): SRIV (Young's simplified refined instrumental
   variables) for each ``B_i/F_i`` by backfitting over the inputs, then rounds of RIV
   that alternate a Hannan-Rissanen noise model (long AR, then an ARMA regression on
   its innovations) with IV steps prefiltered by it;
2. prediction-error refinement by Levenberg-Marquardt from the best few starts, with
   the analytic sensitivity filters (``d eps/d theta`` obtained by filtering,
   `_Problem.jacobian`), in a difference (delta-operator) basis that keeps the
   normal equations solvable at high sampling rates. Every root of the ``F_i``, ``C``
   and ``D`` stays below ``MAX_ROOT`` in modulus, a margin inside the unit circle:
   roots of ``C`` and ``D`` outside the circle are reflected into it (spectrally
   equivalent), a step that puts a root of an ``F_i`` outside is rejected, and roots
   between the margin and the circle are pulled radially onto it (a projected step);
3. optionally a search of the integer delays ``nk_i`` minimising the same loss
   (`_search_delays`).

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
    "MAX_ROOT",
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
# Converged when steps lower the cost by less than this many innovation variances
# (cost / samples): a cost excess of delta variances leaves the parameters about
# sqrt(delta) standard errors (jointly) from the optimum, so ~0.03 here.
_LM_TOL_SIGMA2 = 1e-3
# The stability margin: every root of a returned F_i, C, D has a modulus below this. A
# root at 0.9999 has a time constant of 10^4 samples (100 s at Ts = 0.01, most of a
# trial): a slower mode cannot be told from an integrator within one record, and would
# drift off outside it. Roots beyond it are pulled onto _MAX_RADIUS, a hair inside (so
# that the point is admissible), in the starts and in every step.
MAX_ROOT = 0.9999
_MAX_RADIUS = MAX_ROOT - 1e-6
# Starting values (`_starts`): backfitting rounds of SRIV, then of RIV with a noise model;
# Levenberg-Marquardt runs from the best few of the RIV iterates.
_SRIV_ROUNDS = 4
_RIV_ROUNDS = 8
_N_STARTS = 3
# Long AR of Hannan-Rissanen: order max(floor, factor * (nc + nd)), at most N/_AR_MAX_FRAC.
_AR_ORDER_FLOOR = 20
_AR_ORDER_FACTOR = 4
_AR_MAX_FRAC = 10
# Delay search (`_search_delays`): after screening every candidate delay of one input,
# this many best candidates (and the two neighbours of the current delay) get a
# warm-started prediction-error fit of at most _DELAY_FIT_ITER iterations (enough to
# rank them; the winner is then refined to convergence); coordinate passes stop when
# no delay moves.
_DELAY_FULL_FITS = 2
_DELAY_FIT_ITER = 30
_DELAY_MAX_PASSES = 4
# Tall products in row blocks of at most this many multiply-adds (`_cross`).
_BLAS_BLOCK_SIZE = 200_000
_MIN_BLOCK_ROWS = 16
# Uniform-sampling check in fit_trial (relative to the sample time).
_SAMPLE_TIME_RTOL = 1e-6


# ----------------------------------------------------------------------------------------
# The JAX part: D/C applied to a signal.


def _impulse_response(C: jnp.ndarray, D: jnp.ndarray, n: int) -> jnp.ndarray:
    """First ``n`` samples of the impulse response of ``D(q)/C(q)``: the whole record,
    no truncation. By the recurrence itself (`_prewhiten_scan` on a unit impulse): a
    scan with a carry of ``max(nc, nd)`` numbers, ~0.2 ms for 12,000 samples, and exact
    to rounding where matrix-power doubling of the companion matrix loses up to all
    digits once roots of ``C`` cluster near ``z = 1`` (non-normal powers)."""
    return _prewhiten_scan(C, D, jnp.zeros(n, jnp.result_type(C, D)).at[0].set(1.0))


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
    (`_impulse_response`) by FFT: the only sequential loop is on the impulse, which
    does not depend on ``x``, so it is neither batched under vmap nor differentiated
    when ``C, D`` are constants. ``method="scan"`` runs the recurrence on ``x`` itself
    (``lax.scan``), as a reference and for very short signals.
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

    ``B[i]`` has ``nb_i`` coefficients multiplying ``q^-nk[i], q^-nk[i]-1, ..``; a negative
    ``nk[i]`` is a lead (the output anticipates a previewed input, `fit_trial`). ``F[i]``,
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
        B = tuple(_as_poly(b) for b in self.B)
        F = tuple(_as_poly(f) for f in self.F)
        C, D = _as_poly(self.C), _as_poly(self.D)
        if not all(_is_int(k) for k in self.nk):
            raise ValueError(f"BoxJenkinsModel: delays must be integers, got {self.nk!r}")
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


def _as_poly(p) -> np.ndarray:
    """A fresh 1-D float64 copy (the model owns and freezes its arrays)."""
    return np.array(p, dtype=np.float64).reshape(-1)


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
    if _is_int(nk) or isinstance(nk, range):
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
    """``x(t - k)`` with zeros outside the record (zero initial state; a negative ``k``
    is a lead, with zeros after the record)."""
    if k == 0:
        return x
    out = np.zeros_like(x)
    if 0 < k < x.shape[0]:
        out[k:] = x[:-k]
    elif 0 < -k < x.shape[0]:
        out[:k] = x[-k:]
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
    """Every root inside the stability margin (``MAX_ROOT``)."""
    return _max_root(poly) < MAX_ROOT


def _reflect(poly: np.ndarray, *, max_radius: float = np.inf) -> np.ndarray:
    """Reflect roots outside the unit circle to ``1/conj(r)``, then cap the radius.

    Reflection changes ``P`` by an all-pass factor only (``|P(e^jw)|`` up to a constant),
    so a reflected ``C`` or ``D`` keeps the noise spectrum's shape. Returns a polynomial
    of the same length, the input object itself when nothing changes.
    """
    poly = np.asarray(poly, dtype=np.float64)
    if poly.size <= 1 or _max_root(poly) < min(1.0, max_radius):
        return poly
    roots = []
    for r in np.roots(poly):
        mag = abs(r)
        if mag > 1.0:
            r, mag = r / mag**2, 1.0 / mag  # 1/conj(r) = r / |r|^2
        if mag > max_radius:
            r = r * (max_radius / mag)
        roots.append(r)
    new = np.real(np.poly(roots)) * poly[0]
    return np.concatenate([new, np.zeros(poly.size - new.size)])


def _cross(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A.T @ B`` for tall ``A (n, p)``, ``B (n, q)``, summed over row blocks.

    The blocks are small enough that OpenBLAS runs each product on one thread (it
    threads a gemm above ``m n k ~ 2.6e5``): threading gains nothing at these sizes and,
    measured on a loaded 2-core machine, made each tall product and ``lstsq`` 50-100x
    slower. One call costs ~30% more than a single product on an idle machine.
    """
    B2 = B[:, None] if B.ndim == 1 else B
    rows = max(_MIN_BLOCK_ROWS, _BLAS_BLOCK_SIZE // max(A.shape[1] * B2.shape[1], 1))
    out = np.zeros((A.shape[1], B2.shape[1]))
    for r in range(0, A.shape[0], rows):
        out += A[r : r + rows].T @ B2[r : r + rows]
    return out[:, 0] if B.ndim == 1 else out


def _solve(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Minimum-norm solution of the small square system ``G x = g``, rows and columns
    equilibrated first (regressors of smooth signals differ in scale by decades)."""
    r = np.sqrt(np.sum(G**2, axis=1))
    c = np.sqrt(np.sum(G**2, axis=0))
    r[r == 0.0] = 1.0
    c[c == 0.0] = 1.0
    x = np.linalg.lstsq(G / r[:, None] / c, g / r, rcond=None)[0]
    return x / c


def _ls(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares ``min |A x - b|`` by the normal equations (`_cross`, `_solve`)."""
    return _solve(_cross(A, A), _cross(A, b))


def _autocorrelation(v: np.ndarray, max_lag: int) -> np.ndarray:
    """Biased autocorrelation ``r_k = sum_t v(t) v(t - k) / n``, k = 0..max_lag, by FFT."""
    n = v.shape[0]
    n_fft = scipy.fft.next_fast_len(n + max_lag + 1, real=True)
    spectrum = scipy.fft.rfft(v, n_fft)
    return scipy.fft.irfft(spectrum * np.conj(spectrum), n_fft)[: max_lag + 1] / n


def _yule_walker(v: np.ndarray, order: int) -> np.ndarray:
    """AR polynomial ``[1, a_1, .., a_p]`` of ``v`` by Yule-Walker (Levinson): cheap, and
    minimum phase by construction."""
    r = _autocorrelation(v, order)
    if r[0] == 0.0:
        return np.r_[1.0, np.zeros(order)]
    return np.r_[1.0, -scipy.linalg.solve_toeplitz(r[:order], r[1 : order + 1])]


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

    def project(self, theta):
        """The admissible point nearest ``theta``, or None if an ``F_i`` is unstable.

        A root of ``C`` or ``D`` outside the unit circle is reflected to ``1/conj(r)``:
        that changes ``C/D`` by an all-pass factor only, so the noise spectrum keeps its
        shape (MATLAB reflects ``C`` the same way). A root of ``F_i`` outside would change
        the deterministic response, so such a point is rejected. A root between the
        margin (``MAX_ROOT``) and the circle is moved radially onto the margin (a projected
        step) rather than the step rejected: rejection ended searches against the margin
        at higher costs (docs/performance.md).
        """
        B, F, C, D = self.unpack(theta)
        if any(_max_root(f) >= 1.0 for f in F):
            return None
        F2 = [_reflect(f, max_radius=_MAX_RADIUS) for f in F]
        C2, D2 = (_reflect(p, max_radius=_MAX_RADIUS) for p in (C, D))
        if all(a is b for a, b in zip((*F2, C2, D2), (*F, C, D))):
            return theta
        if not all(_is_stable(p) for p in (*F2, C2, D2)):
            return None  # a clustered root, recomputed, beyond the margin again
        return self.pack(B, F2, C2, D2)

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
    """Minimise ``sum eps^2`` from an admissible ``theta``.

    A step that puts a root of an ``F_i`` on or outside the unit circle is rejected (more
    damping); roots of ``C`` or ``D`` outside are reflected inside, and roots beyond the
    margin pulled onto it (`_Problem.project`).

    Steps are computed in the difference basis (`_Problem.jacobian`) with the columns
    normalised; one symmetric eigendecomposition of the Gauss-Newton matrix serves every
    damping tried in an iteration (an SVD of the Jacobian costs ~100x more here). The
    damping follows the gain ratio (Nielsen's rule). Converged when two successive
    accepted steps each lower the cost by less than ``_LM_TOL_SIGMA2`` innovation
    variances, or when no damping gives an admissible descent step.
    """
    eps, w, v = problem.residuals(theta)
    cost = problem.cost(eps)
    n_cost = problem.y.shape[0] - problem.burn_in
    lam, nu = _LM_LAMBDA0, 2.0
    small_steps = 0
    for _ in range(max_iter):
        J = problem.jacobian(theta, eps, w, v)
        e = eps[problem.burn_in :]
        scale = np.sqrt(np.einsum("ij,ij->j", J, J))
        scale[scale == 0.0] = 1.0
        Js = J / scale
        G = _cross(Js, np.column_stack([Js, e]))
        evals, evecs = np.linalg.eigh(G[:, :-1])
        evals = np.maximum(evals, 0.0)
        g = evecs.T @ G[:, -1]
        accepted = False
        while lam <= _LM_LAMBDA_MAX:
            trial = problem.project(theta - problem.basis @ ((evecs @ (g / (evals + lam))) / scale))
            if trial is not None:
                eps_t, w_t, v_t = problem.residuals(trial)
                cost_t = problem.cost(eps_t)
                predicted = float(np.sum(g**2 * (evals + 2 * lam) / (evals + lam) ** 2))
                if cost_t < cost:
                    rho = (cost - cost_t) / max(predicted, np.finfo(float).tiny)
                    lam = max(lam * max(1 / 3, 1 - (2 * rho - 1) ** 3), _LM_LAMBDA_MIN)
                    nu = 2.0
                    accepted = True
                    break
            lam *= nu
            nu *= 2.0
        if not accepted:
            break
        decrease = cost - cost_t
        theta, eps, w, v, cost = trial, eps_t, w_t, v_t, cost_t
        small_steps = small_steps + 1 if decrease <= _LM_TOL_SIGMA2 * cost / n_cost else 0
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
    theta = _solve(_cross(zeta, phi), _cross(zeta, yf[start:]))
    F_new = _reflect(np.concatenate([[1.0], theta[:nf]]), max_radius=_MAX_RADIUS)
    return theta[nf:], F_new


def _noise_start(v, nc, nd, start):
    """Hannan-Rissanen ARMA start of ``D v = C e`` from the deterministic residual ``v``:
    a long AR (Yule-Walker) gives innovations ``e_hat``; then ``v - e_hat`` is regressed
    on past ``v`` and past ``e_hat``. Both polynomials are returned stabilised."""
    one = np.ones(1)
    if nc == 0 and nd == 0:
        return one, one
    v = v[start:]
    if nc == 0:
        return one, _reflect(_yule_walker(v, nd), max_radius=_MAX_RADIUS)
    order = max(_AR_ORDER_FLOOR, _AR_ORDER_FACTOR * (nc + nd))
    order = max(min(order, v.shape[0] // _AR_MAX_FRAC), nc + nd)
    e_hat = lfilter(_yule_walker(v, order), [1.0], v)  # innovations of the long AR
    regs = [_lagged(e_hat, range(1, nc + 1), order)]
    if nd:
        regs.insert(0, -_lagged(v, range(1, nd + 1), order))
    theta = _ls(np.concatenate(regs, axis=1), v[order:] - e_hat[order:])
    D = np.r_[1.0, theta[:nd]]
    C = np.r_[1.0, theta[nd:]]
    return _reflect(C, max_radius=_MAX_RADIUS), _reflect(D, max_radius=_MAX_RADIUS)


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
    if not candidates:  # cannot happen with stabilised starts; a safe fallback regardless
        B = [np.zeros(nb) for nb in s.nb]
        F = [np.ones(1 + nf) for nf in s.nf]
        candidates.append((np.inf, problem.pack(B, F, np.ones(1 + s.nc), np.ones(1 + s.nd))))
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


def _fit_fixed(
    y, U, s: _Structure, nk, burn_in, theta0=None, max_iter=_LM_MAX_ITER, n_starts=_N_STARTS
) -> _Fit:
    """Prediction-error fit at fixed delays: Levenberg-Marquardt from ``theta0`` if given
    (a warm start), else from the best ``n_starts`` of `_starts`, keeping the lowest cost."""
    problem = _Problem(y, U, s, nk, burn_in)
    if theta0 is not None and problem.admissible(theta0):
        starts = [theta0]
    else:
        starts = _starts(problem)[:n_starts]
    best = None
    for start in starts:
        theta, cost = _levenberg_marquardt(problem, start, max_iter)
        if best is None or cost < best[1]:
            best = (theta, cost)
    return _Fit(tuple(nk), best[0], best[1], problem)


def _finish(fit: _Fit) -> BoxJenkinsModel:
    """The model of a fit, ``C`` (and ``D``) reflected into the unit circle, every root
    inside the margin.

    The search already keeps every root inside (`_Problem.project`), so this only
    guards the result; should it change anything, the loss is recomputed.
    """
    problem = fit.problem
    theta = problem.project(fit.theta)
    theta = fit.theta if theta is None else theta
    cost = fit.cost if theta is fit.theta else problem.cost(problem.residuals(theta)[0])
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


def _difference_lags(x: np.ndarray, first: int, count: int, start: int) -> np.ndarray:
    """The lags ``first .. first + count - 1`` of ``x`` in the difference basis of
    `_Problem.jacobian` (same span, far better conditioned for smooth signals)."""
    diffs = [x]
    for _ in range(count - 1):
        diffs.append(np.diff(diffs[-1], prepend=0.0))
    return np.stack(
        [_lagged(diffs[j], [first + count - 1 - j], start)[:, 0] for j in range(count)], axis=1
    )


def _arx_delays(y, U, s: _Structure, candidates, burn_in) -> list[int]:
    """Initial delays: coordinate search of an ARX(max nf, nb) loss (as MATLAB delayest).

    Normal equations in the difference basis; for input ``i`` the products with the
    other regressors are formed once, so each candidate delay adds ``nb`` columns.
    """
    m = U.shape[1]
    na = max(max(s.nf), 1)
    target = y[burn_in:]
    ylags = _difference_lags(y, 1, na, burn_in)
    nk = [c[len(c) // 2] for c in candidates]
    for _ in range(2):
        for i in range(m):
            cands = candidates[i]
            if len(cands) == 1:
                continue
            others = [_difference_lags(U[:, j], nk[j], s.nb[j], burn_in) for j in range(m)]
            fixed = np.concatenate([ylags, *(others[j] for j in range(m) if j != i)], axis=1)
            G_ff, g_f = _cross(fixed, fixed), _cross(fixed, target)
            costs = []
            for k in cands:
                X = _difference_lags(U[:, i], k, s.nb[i], burn_in)
                G_fx = _cross(fixed, X)
                G = np.block([[G_ff, G_fx], [G_fx.T, _cross(X, X)]])
                g = np.concatenate([g_f, _cross(X, target)])
                theta = _solve(G, g)
                costs.append(float(target @ target - 2 * theta @ g + theta @ G @ theta))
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
                fits[trial_nk] = _fit_fixed(y, U, s, trial_nk, burn_in, theta0, _DELAY_FIT_ITER)
            others = current.nk[:i] + current.nk[i + 1 :]
            best = min(
                (f for t, f in fits.items() if t[:i] + t[i + 1 :] == others),
                key=lambda f: f.cost,
            )
            if best.cost < current.cost:
                current, moved = best, True
        if not moved:
            break
    # Refine the winner to convergence; a fresh start at the chosen delays guards
    # against a warm-start chain that settled in a poorer local minimum.
    refined = _fit_fixed(y, U, s, current.nk, burn_in, current.theta)
    fresh = _fit_fixed(y, U, s, current.nk, burn_in, n_starts=1)
    return min(refined, fresh, key=lambda f: f.cost)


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


# Delay ranges searched for the driver experiment (seconds): sensory and neuromuscular
# lags stay under 0.4 s; with preview the steering may anticipate the target by about
# the preview time plus the target shift (Table 5: 0.85 + 0.55 s), and on synthetic
# A9 data a search capped at 0.6 s lost a third of the VAF.
MAX_DELAY_S = 0.4
MAX_LEAD_S = 1.5


def trial_delay_ranges(Ts: float, preview: bool) -> dict[str, range]:
    """Delay candidates (samples) per forcing input for a trial sampled at ``Ts``: leads
    on ``f_t`` only where the driver previews the target."""
    d = round(MAX_DELAY_S / Ts)
    lead = round(MAX_LEAD_S / Ts) if preview else 0
    return {"f_t": range(-lead, d), "f_v": range(d), "f_w": range(d)}


def fit_trial(
    t,
    delta,
    forcing: Mapping[str, np.ndarray],
    *,
    order: int = 5,
    nk_range: range | Mapping[str, range] = range(40),
) -> tuple[BoxJenkinsModel, dict]:
    """Box-Jenkins fit of one trial (paper §4.1, MODEL.md §10), orders ``order``.

    ``delta`` (steering angle) is modelled from the trial's non-zero forcing inputs among
    ``f_t, f_v, f_w`` (in that order; missing, ``None`` or identically zero ones are left
    out, other keys ignored) with ``nb = nf = nc = nd = order`` and each delay searched over
    ``nk_range`` (samples): one range for every input or one per input name (inputs not
    named get ``range(40)``). A range may reach below zero: with preview the driver
    steers ahead of the target, so the best ``f_t`` "delay" is a lead. A lead is fitted
    on the input advanced by the recorded samples that follow (not zeros), so the
    cost window sees the true future input.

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
        raise TypeError("fit_trial: forcing must be a dict of named input signals")
    names, columns = [], []
    for name in FORCING_INPUTS:
        if forcing.get(name) is None:
            continue
        sig = _as_signal(name, forcing[name])
        if sig.shape[0] != t.shape[0]:
            raise ValueError(f"{name} has {sig.shape[0]} samples, t has {t.shape[0]}")
        if np.any(sig):
            names.append(name)
            columns.append(sig)
    if not columns:
        raise ValueError(f"fit_trial: no non-zero forcing input among {FORCING_INPUTS}")
    ranges = nk_range if isinstance(nk_range, Mapping) else dict.fromkeys(names, nk_range)
    candidates = []
    for name in names:
        r = ranges.get(name, range(40))
        delays = list(r) if _iterable(r) else None
        if not delays or not all(_is_int(k) for k in delays):
            raise ValueError(
                f"fit_trial: nk_range for {name} must be a non-empty range of integer "
                f"delays, got {r!r}"
            )
        candidates.append(delays)
    # Leads: fit on inputs advanced by `lead` samples, delays shifted to >= 0.
    lead = [max(0, -min(c)) for c in candidates]
    shifted = [[k + s for k in c] for c, s in zip(candidates, lead)]
    U = np.stack(columns, axis=1)
    U_fit = np.stack([_delay(x, -s) for x, s in zip(columns, lead)], axis=1)
    id_mask = window_mask(t, ID_WINDOW)
    if not np.any(id_mask):
        raise ValueError(
            f"fit_trial: the record does not cover the identification window {ID_WINDOW}"
        )
    id_idx = np.flatnonzero(id_mask)
    start, stop = int(id_idx[0]), int(id_idx[-1]) + 1
    structure = _Structure((order,) * len(names), (order,) * len(names), order, order)
    burn_in = max(start, structure.max_lag([max(c) for c in shifted]))
    model = fit_box_jenkins_delays(
        delta[:stop],
        U_fit[:stop],
        nb=order,
        nc=order,
        nd=order,
        nf=order,
        nk_range=shifted,
        burn_in=burn_in,
    )
    model = dataclasses.replace(model, nk=tuple(k - s for k, s in zip(model.nk, lead)))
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
