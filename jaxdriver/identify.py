"""Parametric identification (paper §4.2, MODEL.md §10-11): the weighted prediction
error of eq. 13, a search space over the eleven parameters, a CMA-ES search over a
population evaluated on every JAX device, and bounded Levenberg-Marquardt refinement
with the exact (forward-mode) Jacobian.

Data flow: ``u`` (search coordinates in ``[0, 1]^p``) -> ``SearchSpace.params`` ->
``predict_experiment`` -> ``Objective.errors`` (eps, eq. 13) -> cost. The multi-step
procedure of Table 3 that strings these together is ``procedure.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft
import scipy.linalg
import scipy.signal

from jaxdriver.experiment import PARAM_NAMES, PER_VEHICLE, SEARCH_BOUNDS, DriverParams, Experiment
from jaxdriver.metrics import ID_WINDOW, window_mask
from jaxdriver.population import jacobian_population, map_population
from jaxdriver.simulate import (
    PreparedExperiment,
    parameter_columns,
    predict_experiment,
    prepare,
)

LOWPASS_RAD_S = 30.0  # eq. 13: (30 / (s + 30))^2 keeps high-frequency errors in check
# Positive scale parameters are searched on a log axis, delays and times on a linear one.
LOG_SCALE = ("q_delta", "V_a", "V_w", "V_p", "W", "w_nm", "z_nm")
# A member whose prediction failed (ok = False) costs this many times the cost of
# predicting no steering at all: finite, and worse than any prediction that exists.
FAILED_COST_FACTOR = 1e6


# ---------------------------------------------------------------------------
# The objective (eq. 13).


def lowpass(Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """``(30 / (s + 30))^2`` discretised with a zero-order hold at ``Ts``: ``(b, a)``
    of the discrete transfer function in ``q^-1`` (``scipy.signal.lfilter`` order)."""
    w = LOWPASS_RAD_S
    b, a, _ = scipy.signal.cont2discrete(([w * w], [1.0, 2 * w, w * w]), Ts, method="zoh")
    return np.ravel(b), np.ravel(a)


def weighting_response(C, D, Ts: float, n: int) -> np.ndarray:
    """First ``n`` samples of the impulse response of ``(D/C)(q) (30/(s+30))^2`` (eq. 13,
    the noise model's inverse ``1/H_n = D/C`` with monic ``C, D`` in MATLAB order),
    zero state at ``k = 0``; shape ``(n,)``."""
    b, a = lowpass(Ts)
    impulse = np.zeros(n)
    impulse[0] = 1.0
    C, D = np.asarray(C, float), np.asarray(D, float)
    return scipy.signal.lfilter(b, a, scipy.signal.lfilter(D, C, impulse))


class Objective(eqx.Module):
    """The weighted prediction error of a set of trials (eq. 13) as arrays.

    Per trial ``name``: ``spectra[name]``, the weighting's spectrum (``rfft`` of its
    length-``N`` impulse response at a transform length ``>= 2N - 1``, so that the
    product is a linear convolution from zero state); ``weighted[name]``, the weighting
    applied to the measured steering ``delta_exp``; ``windows[name]``, the samples
    ``[start, stop)`` the cost covers; ``weights[name]``, the trial's share of the
    cost (data, not structure: ``for_trials`` moves the cost onto some trials without
    a new compile). Built by ``make_objective``.
    """

    prepared: PreparedExperiment
    spectra: dict
    weighted: dict
    weights: dict
    windows: dict = eqx.field(static=True)

    @property
    def names(self) -> tuple[str, ...]:
        return self.prepared.names

    def for_trials(self, names) -> Objective:
        """The same objective averaged over ``names`` only (the others weigh 0)."""
        names = set(names)
        unknown = names - set(self.names)
        if unknown or not names:
            raise ValueError(f"for_trials: not trials of the objective: {sorted(unknown)}")
        w = {n: jnp.asarray(float(n in names) / len(names)) for n in self.names}
        return dataclasses.replace(self, weights=w)

    def _filter(self, name, x):
        """The weighting applied along axis 0 of ``x`` (``(N,)`` or ``(N, p)``), over
        the trial's window; zeros for a trial that does not count (its transforms
        skipped by a ``cond``)."""
        n = x.shape[0]
        start, stop = self.windows[name]
        spectrum = self.spectra[name]
        L = 2 * (spectrum.shape[0] - 1)

        def weigh(x):
            X = jnp.fft.rfft(x, L, axis=0)
            y = jnp.fft.irfft(X * spectrum.reshape((-1,) + (1,) * (x.ndim - 1)), L, axis=0)
            return y[:n][start:stop]

        skip = lambda x: jnp.zeros((stop - start,) + x.shape[1:], x.dtype)
        return jax.lax.cond(self.weights[name] > 0, weigh, skip, x)

    def errors(self, deltas: dict) -> dict:
        """``eps = W (delta_sim - delta_exp)`` over each trial's window (eq. 13):
        ``deltas[name]`` shaped ``(N,)`` -> ``(n_window,)``; zeros for a trial that
        does not count."""
        out = {}
        for name in self.names:
            start, stop = self.windows[name]
            out[name] = jnp.where(self.weights[name] > 0, self._filter(name, deltas[name])
                                  - self.weighted[name][start:stop], 0.0)
        return out

    def error_jacobians(self, jacobians: dict) -> dict:
        """``d eps / d theta = W d delta_sim / d theta`` over each window:
        ``(N, p)`` -> ``(n_window, p)``; zeros for a trial that does not count."""
        return {name: self._filter(name, jacobians[name]) for name in self.names}

    def active(self) -> dict:
        """The trials that count (weight > 0): the others skip their estimator, closed
        loop and weighting."""
        return {n: self.weights[n] > 0 for n in self.names}

    def _ok(self, preds):
        """Every trial that counts has a prediction."""
        return jnp.all(jnp.stack([preds[n].ok | (self.weights[n] == 0) for n in self.names]))

    def reference_cost(self):
        """The cost of predicting no steering (``delta_sim = 0``), the scale of a
        failed member's cost."""
        return sum(self.weights[n] * jnp.mean(self.weighted[n][slice(*self.windows[n])] ** 2)
                   for n in self.names)

    def cost(self, params: dict[str, DriverParams]):
        """``sum over trials of weight * mean(eps^2)`` over their windows (by default
        the mean over trials), and ``ok``: every trial that counts has a prediction.
        A failed member costs ``FAILED_COST_FACTOR`` times ``reference_cost()`` (finite,
        never NaN)."""
        preds = predict_experiment(params, self.prepared, self.active())
        eps = self.errors({k: p.delta for k, p in preds.items()})
        c = sum(self.weights[n] * jnp.mean(eps[n] ** 2) for n in self.names)
        ok = self._ok(preds) & jnp.isfinite(c)
        return jnp.where(ok, c, FAILED_COST_FACTOR * self.reference_cost()), ok


def make_objective(experiment: Experiment, noise_models: dict, *, window=ID_WINDOW,
                   prepared: PreparedExperiment | None = None, **prepare_options) -> Objective:
    """The objective of eq. 13 for the trials of ``experiment`` (every trial needs its
    measured ``delta``).

    ``noise_models[name]`` is the trial's Box-Jenkins noise model: a
    ``BoxJenkinsModel`` or any object with monic ``C`` and ``D``; ``None`` (or a missing
    name) weights by the low-pass alone. ``window`` (seconds, default 15-90 s) is the
    part of each trial the cost covers; the filters run from the record's first sample.
    ``prepared`` reuses an experiment already prepared (else ``prepare(experiment,
    **prepare_options)``).
    """
    prepared = prepare(experiment, **prepare_options) if prepared is None else prepared
    spectra, weighted, windows = {}, {}, {}
    for name in prepared.names:
        trial = experiment.trials[name]
        if trial.delta is None:
            raise ValueError(f"trial {name} has no measured steering (delta)")
        n = trial.n_samples
        idx = np.flatnonzero(window_mask(experiment.time(name), window))
        if idx.size == 0:
            raise ValueError(f"trial {name} ({n * experiment.Ts:g} s) does not reach the "
                             f"window {window[0]:g}-{window[1]:g} s")
        model = noise_models.get(name)
        C, D = (1.0,), (1.0,)
        if model is not None:
            C, D = model.C, model.D
        h = weighting_response(C, D, experiment.Ts, n)
        L = scipy.fft.next_fast_len(2 * n - 1, real=True)
        L += L % 2  # even, so that the spectrum's length gives L back
        spectra[name] = jnp.fft.rfft(jnp.asarray(h), L)
        weighted[name] = jnp.asarray(scipy.signal.fftconvolve(trial.delta, h)[:n])
        windows[name] = (int(idx[0]), int(idx[-1]) + 1)
    weights = {n: jnp.asarray(1.0 / len(prepared.names)) for n in prepared.names}
    return Objective(prepared, spectra, weighted, weights, windows)


# ---------------------------------------------------------------------------
# The search space.


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """Which parameters are free, and the box each is searched in.

    ``columns`` are ``(name, vehicle)`` pairs (``simulate.parameter_columns``): a
    per-vehicle parameter (``q_delta``, ``T_t``) has a column per vehicle it is free
    for, a shared one a column with ``vehicle = None``. The search coordinate
    ``u in [0, 1]`` maps to ``x = lo (hi/lo)^u`` for the ``LOG_SCALE`` parameters and
    ``x = lo + (hi - lo) u`` for delays and times. Parameters not in ``columns`` keep
    the values of the ``base`` passed to ``params``.
    """

    columns: tuple[tuple[str, str | None], ...]
    bounds: tuple[tuple[float, float], ...]

    def __post_init__(self):
        if len(self.columns) != len(self.bounds) or not self.columns:
            raise ValueError("SearchSpace: one box per column, at least one column")
        for (name, vehicle), (lo, hi) in zip(self.columns, self.bounds):
            if name not in PARAM_NAMES:
                raise ValueError(f"unknown parameter {name!r}")
            if (vehicle is None) == (name in PER_VEHICLE):
                raise ValueError(f"parameter {name}: a per-vehicle parameter needs a vehicle,"
                                 " a shared one none")
            if not lo < hi or (name in LOG_SCALE and lo <= 0):
                raise ValueError(f"parameter {name}: bad search box [{lo}, {hi}]")

    @classmethod
    def of(cls, free, vehicles, *, bounds: dict | None = None,
           fixed_per_vehicle: dict | None = None) -> SearchSpace:
        """Columns for the parameters ``free`` over ``vehicles``; ``bounds`` override
        ``SEARCH_BOUNDS``; ``fixed_per_vehicle`` maps a per-vehicle parameter to the
        vehicles it stays fixed for (the paper's ``{"T_t": ("fast",)}``)."""
        bounds = {**SEARCH_BOUNDS, **(bounds or {})}
        fixed = fixed_per_vehicle or {}
        cols = []
        for name in free:
            if name not in PARAM_NAMES:
                raise ValueError(f"unknown parameter {name!r}; known: {', '.join(PARAM_NAMES)}")
            if name in PER_VEHICLE:
                cols += [(name, v) for v in sorted(vehicles) if v not in fixed.get(name, ())]
            else:
                cols.append((name, None))
        return cls(tuple(cols), tuple(tuple(map(float, bounds[n])) for n, _ in cols))

    @property
    def size(self) -> int:
        return len(self.columns)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(n if v is None else f"{n} ({v})" for n, v in self.columns)

    def _log(self):
        return np.array([n in LOG_SCALE for n, _ in self.columns])

    def _ratio(self):
        lo, hi = np.array(self.bounds).T
        return lo, hi, np.log(np.where(self._log(), hi / lo, 2.0))

    def values(self, u) -> np.ndarray:
        """Parameter values ``x`` of search coordinates ``u`` (``(..., p)``); ``u`` in
        ``[0, 1]`` maps into the box, its ends exactly onto the box's (``lo e^ratio``
        alone rounds past ``hi``, which the refinement's start check rejects)."""
        lo, hi, ratio = self._ratio()
        u = np.asarray(u, float)
        x = np.where(self._log(), lo * np.exp(u * ratio), lo + (hi - lo) * u)
        return np.where(u >= 1.0, hi, np.where(u <= 0.0, lo, x))

    def coordinates(self, x) -> np.ndarray:
        """Inverse of ``values``."""
        lo, hi, ratio = self._ratio()
        x = np.asarray(x, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            geo = np.log(x / lo) / ratio
        return np.where(self._log(), geo, (x - lo) / (hi - lo))

    def scale(self, u) -> np.ndarray:
        """``dx/du`` at ``u`` (``(..., p)``), for the chain rule and the standard errors."""
        lo, hi, ratio = self._ratio()
        return np.where(self._log(), self.values(u) * ratio, hi - lo)

    def params(self, U, base: dict[str, DriverParams]) -> dict[str, DriverParams]:
        """``base`` (vehicle -> parameters) with the free values set from ``U``: one
        member for ``U`` shaped ``(p,)``, a population (every field ``(P,)``) for
        ``(P, p)``."""
        X = self.values(U)
        lead = X.shape[:-1]
        out = {}
        for v, p in base.items():
            fields = {n: np.broadcast_to(np.asarray(getattr(p, n), float), lead)
                      for n in PARAM_NAMES}
            for j, (n, veh) in enumerate(self.columns):
                if veh in (None, v):
                    fields[n] = X[..., j]
            out[v] = DriverParams(**{n: jnp.asarray(fields[n]) for n in PARAM_NAMES})
        return out

    def jacobian_columns(self, vehicles) -> np.ndarray:
        """Indices of this space's columns among ``parameter_columns(vehicles)``, the
        columns of ``population_residuals``'s Jacobian."""
        every = parameter_columns(vehicles)
        return np.array([every.index(c) for c in self.columns])

    def read(self, params: dict[str, DriverParams]) -> np.ndarray:
        """The free values ``x`` held in ``params`` (the first vehicle's, for a shared
        parameter)."""
        first = min(params)
        return np.array([float(getattr(params[v or first], n)) for n, v in self.columns])

    def check_inside(self, x, where: str = "start") -> None:
        """ValueError naming the first value outside its box."""
        for label, value, (lo, hi) in zip(self.labels, np.asarray(x), self.bounds):
            if not lo <= value <= hi:
                raise ValueError(f"{where}: {label}={value:g} is outside the search box "
                                 f"[{lo:g}, {hi:g}]")


# ---------------------------------------------------------------------------
# Population cost and Jacobian: one call each evaluates members on every device.


@jax.jit
def population_cost(params: dict[str, DriverParams], objective: Objective):
    """Cost and ``ok`` of each member of ``params`` (every field with a leading
    population axis ``(P,)``): ``(P,)`` each. Members are spread over the devices
    (``population.map_population``); one compiled program serves every free set and
    every choice of trial weights."""
    return map_population(lambda q, o: o.cost(q), params, objective)


@jax.jit
def population_residuals(params: dict[str, DriverParams], objective: Objective):
    """Residuals and their Jacobians for each member of ``params`` (leading axis
    ``(P,)``).

    The residual vector ``r`` (``(P, m)``) stacks each trial's
    ``sqrt(weight / n_window) eps``, so that ``r' r`` is the cost; ``J = dr/dtheta``
    (``(P, m, c)``) over every column of ``parameter_columns(params)`` by forward mode
    (``prediction_jacobian``), so that steps with different free sets share one
    compiled program. ``ok`` (``(P,)``): every trial that counts has a prediction (else
    ``r`` and ``J`` are zeros). ``deltas[name]`` (``(P, N)``): the predictions.
    """
    preds, jacs = jacobian_population(params, objective.prepared, objective.active())

    def member(pred, jac):
        eps = objective.errors({k: p.delta for k, p in pred.items()})
        Jeps = objective.error_jacobians(jac)
        w = {k: jnp.sqrt(objective.weights[k] / eps[k].shape[0]) for k in objective.names}
        # A trial that does not count adds zero rows (``errors``), whatever its prediction.
        r = jnp.concatenate([eps[k] * w[k] for k in objective.names])
        J = jnp.concatenate([Jeps[k] * w[k] for k in objective.names])
        ok = objective._ok(pred) & jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(J))
        return jnp.where(ok, r, 0.0), jnp.where(ok, J, 0.0), ok

    r, J, ok = jax.vmap(member)(preds, jacs)
    return r, J, ok, {k: p.delta for k, p in preds.items()}


# ---------------------------------------------------------------------------
# Evolution strategy: CMA-ES (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016)
# in the unit box, infeasible samples mirrored back into it.


class CMAState(NamedTuple):
    """CMA-ES state: mean ``(p,)``, step size, covariance ``(p, p)``, evolution paths
    ``(p,)``, the generation count, and the best member seen (coordinates, cost)."""

    mean: jnp.ndarray
    sigma: jnp.ndarray
    cov: jnp.ndarray
    path_c: jnp.ndarray
    path_sigma: jnp.ndarray
    generation: jnp.ndarray
    best_u: jnp.ndarray
    best_cost: jnp.ndarray


def cma_init(mean, sigma: float) -> CMAState:
    """The state before the first generation: ``mean`` in ``[0, 1]^p``, isotropic
    step ``sigma`` (0.3 covers the box)."""
    mean = jnp.asarray(mean, jnp.float64)
    p = mean.shape[0]
    z = jnp.zeros(p)
    return CMAState(mean, jnp.asarray(sigma, jnp.float64), jnp.eye(p), z, z,
                    jnp.asarray(0), mean, jnp.asarray(jnp.inf))


def _cma_constants(p: int, population: int):
    mu = population // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / np.sum(w**2)
    cc = (4 + mueff / p) / (p + 4 + 2 * mueff / p)
    cs = (mueff + 2) / (p + mueff + 5)
    c1 = 2 / ((p + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((p + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (p + 1)) - 1) + cs
    chi = math.sqrt(p) * (1 - 1 / (4 * p) + 1 / (21 * p * p))
    return mu, w, mueff, cc, cs, c1, cmu, damps, chi


def _mirror(u):
    """Reflect coordinates into ``[0, 1]`` (period 2), so a sample near a wall stays
    near it."""
    r = jnp.mod(u, 2.0)
    return jnp.where(r > 1.0, 2.0 - r, r)


@functools.partial(jax.jit, static_argnames=("population",))
def cma_ask(state: CMAState, key, *, population: int):
    """``population`` candidates ``(population, p)`` in the box, drawn from
    ``N(mean, sigma^2 cov)`` with ``key`` and mirrored into ``[0, 1]``."""
    p = state.mean.shape[0]
    vals, vecs = jnp.linalg.eigh(state.cov)
    root = vecs * jnp.sqrt(jnp.maximum(vals, 0.0))
    z = jax.random.normal(key, (population, p))
    return _mirror(state.mean + state.sigma * z @ root.T)


@jax.jit
def cma_tell(state: CMAState, U, costs) -> CMAState:
    """The state after a generation: candidates ``U`` (``(P, p)``, as asked) and their
    ``costs`` (``(P,)``; infeasible members carry large finite costs)."""
    P, p = U.shape
    mu, w, mueff, cc, cs, c1, cmu, damps, chi = _cma_constants(p, P)
    order = jnp.argsort(costs)
    y = (U[order[:mu]] - state.mean) / state.sigma
    y_w = w @ y
    mean = state.mean + state.sigma * y_w
    vals, vecs = jnp.linalg.eigh(state.cov)
    inv_root = (vecs / jnp.sqrt(jnp.maximum(vals, 1e-300))) @ vecs.T
    g = state.generation + 1
    ps = (1 - cs) * state.path_sigma + math.sqrt(cs * (2 - cs) * mueff) * inv_root @ y_w
    ps_norm = jnp.linalg.norm(ps)
    hsig = ps_norm / jnp.sqrt(1 - (1 - cs) ** (2 * g)) / chi < 1.4 + 2 / (p + 1)
    pc = (1 - cc) * state.path_c + hsig * math.sqrt(cc * (2 - cc) * mueff) * y_w
    cov = ((1 - c1 - cmu) * state.cov
           + c1 * (jnp.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * state.cov)
           + cmu * (y.T * w) @ y)
    cov = 0.5 * (cov + cov.T)
    # The box is the unit cube: a step larger than it only wastes samples.
    sigma = jnp.minimum(state.sigma * jnp.exp(cs / damps * (ps_norm / chi - 1)), 1.0)
    i = order[0]
    better = costs[i] < state.best_cost
    return CMAState(mean, sigma, cov, pc, ps, g,
                    jnp.where(better, U[i], state.best_u),
                    jnp.where(better, costs[i], state.best_cost))


# ---------------------------------------------------------------------------
# Refinement: bounded Levenberg-Marquardt on the residuals.


@dataclasses.dataclass(frozen=True)
class Refinement:
    """Result of ``refine``: coordinates ``u`` and values ``x`` of the free parameters,
    the cost ``r' r`` there and at the start, iterations and evaluations made, why it stopped, the residuals'
    Jacobian at ``u`` (``(m, p)``), the approximate covariance of ``x`` and the
    predictions ``delta_sim`` there (by trial)."""

    u: np.ndarray
    x: np.ndarray
    cost: float
    start_cost: float
    iterations: int
    evaluations: int
    reason: str
    jacobian: np.ndarray
    covariance: np.ndarray
    deltas: dict

    @property
    def standard_errors(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def correlation(self) -> np.ndarray:
        se = self.standard_errors
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.covariance / np.outer(se, se)


def covariance(J: np.ndarray, r: np.ndarray, *, max_lag: int = 200) -> np.ndarray:
    """Approximate covariance of the free parameters at a least-squares solution.

    ``J`` (``(m, p)``) is ``dr/dx`` in parameter units, ``r`` the residuals (``(m,)``).
    Gauss-Newton: ``s^2 (J'J)^+`` with ``s^2 = r'r / (m - p)``, inflated by
    ``1 + 2 sum_k rho_k`` (the residuals' autocorrelation summed over lags up to the
    first non-positive one, at most ``max_lag``): the low-pass of eq. 13 correlates
    neighbouring samples, so ``m`` overstates the independent ones.
    """
    m, p = J.shape
    s2 = float(r @ r) / max(m - p, 1)
    rc = r - r.mean()
    acf = np.correlate(rc, rc, mode="full")[m - 1: m + max_lag] / max(float(rc @ rc), 1e-300)
    k = 1
    inflation = 1.0
    while k < acf.size and acf[k] > 0:
        inflation += 2 * acf[k]
        k += 1
    return s2 * inflation * np.linalg.pinv(J.T @ J)


def levenberg_marquardt(residuals: Callable, u0, *, lower=0.0, upper=1.0, max_iter: int = 50,
           ftol: float = 1e-7, xtol: float = 1e-8, gtol: float = 1e-8,
           damping: float = 1e-3, progress: Callable | None = None):
    """Bounded Levenberg-Marquardt from ``u0`` (``(p,)``) in the box
    ``[lower, upper]``.

    ``residuals(U)`` takes candidates ``(K, p)`` and returns ``(r, J, ok)``: residuals
    ``(K, m)``, Jacobians ``(K, m, p)`` and feasibility ``(K,)``; each iteration
    evaluates two candidate steps together (damping ``lam`` and ``10 lam``, one per
    device when there are two) and keeps the better one that lowers ``r' r``. The
    step solves ``(J'J + lam diag(J'J)) du = -J'r`` on the variables not held at a
    bound by their gradient, and is clipped to the box. Stops when the cost falls by
    less than ``ftol`` relatively, the step is shorter than ``xtol``, the largest
    projected gradient component ``|J'r|`` is below ``gtol`` times the cost ``r'r``,
    or after ``max_iter`` iterations.

    Returns ``(u, r, J, cost, iterations, evaluations, reason, start_cost)``.
    """
    u = np.clip(np.asarray(u0, float), lower, upper)
    r, J, ok = (np.asarray(a)[0] for a in residuals(np.stack([u, u])))
    evaluations = 1
    if not ok:
        raise ValueError("levenberg_marquardt: the model has no prediction at the start")
    cost = start_cost = float(r @ r)
    lam = damping
    reason = "max_iter"
    it = 0
    for it in range(1, max_iter + 1):
        g = J.T @ r
        H = J.T @ J
        held = ((u <= lower) & (g > 0)) | ((u >= upper) & (g < 0))
        free = ~held
        if np.max(np.abs(g[free]), initial=0.0) <= gtol * cost:
            reason = "gtol"
            break
        while True:
            steps = []
            for factor in (1.0, 10.0):
                Hf = H[np.ix_(free, free)]
                A = Hf + lam * factor * np.diag(np.maximum(np.diag(Hf), 1e-12 * np.trace(Hf)))
                du = np.zeros_like(u)
                du[free] = scipy.linalg.solve(A, -g[free], assume_a="pos")
                steps.append(np.clip(u + du, lower, upper))
            rr, JJ, oo = (np.asarray(a) for a in residuals(np.stack(steps)))
            evaluations += 1
            costs = np.where(oo, np.einsum("km,km->k", rr, rr), np.inf)
            k = int(np.argmin(costs))
            if costs[k] < cost:
                break
            lam *= 100.0
            if lam > 1e12:
                break
        if not costs[k] < cost:
            reason = "no_descent"
            break
        step = np.linalg.norm(steps[k] - u)
        decrease = (cost - costs[k]) / cost
        u, r, J, cost = steps[k], rr[k], JJ[k], float(costs[k])
        lam = lam * (0.3 if k == 0 else 10.0)
        if progress is not None:
            progress(it, cost)
        if decrease < ftol:
            reason = "ftol"
            break
        if step < xtol:
            reason = "xtol"
            break
    return u, r, J, cost, it, evaluations, reason, start_cost


# ---------------------------------------------------------------------------
# The verbs.


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """Result of ``search``: the best member's coordinates and values, its cost, the
    best cost after each generation, and the final CMA-ES state."""

    u: np.ndarray
    x: np.ndarray
    cost: float
    history: tuple[float, ...]
    state: CMAState


def _save_state(path, state: CMAState, history) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, history=np.asarray(history, float),
                 **{k: np.asarray(v) for k, v in state._asdict().items()})
    tmp.replace(path)  # atomic: a kill leaves the previous checkpoint whole


def _load_state(path) -> tuple[CMAState, list[float]]:
    with np.load(path) as data:
        state = CMAState(**{k: jnp.asarray(data[k]) for k in CMAState._fields})
        return state, data["history"].tolist()


def search(objective: Objective, space: SearchSpace, base: dict[str, DriverParams], *,
           key, population: int = 16, generations: int = 60, mean=None,
           sigma: float = 0.3, checkpoint=None, progress: Callable | None = None
           ) -> SearchResult:
    """CMA-ES over the free parameters of ``space`` (the others as in ``base``).

    Each generation draws ``population`` candidates from ``fold_in(key, generation)``
    and costs them in one ``population_cost`` call (members spread over the devices).
    ``mean`` (values ``x``, default the box's centre in search coordinates) and
    ``sigma`` (in the unit box) start the search; a given ``mean`` is also the last
    candidate of the first generation, so the result is never worse than the start. ``checkpoint``: a file path; the
    state is written there after every generation, and a search started with an
    existing checkpoint continues from it, with the same result as without a stop.
    ``progress(generation, best_cost)`` is called after each generation.
    """
    path = None if checkpoint is None else pathlib.Path(checkpoint)
    u0 = np.full(space.size, 0.5) if mean is None else np.clip(space.coordinates(mean), 0, 1)
    if path is not None and path.exists():
        state, history = _load_state(path)
    else:
        state, history = cma_init(u0, sigma), []
    # Host arrays between the calls: a device array's sharding (the costs come back
    # spread over the devices) would make the next call compile again.
    host = functools.partial(jax.tree.map, np.asarray)
    state = host(state)
    while int(state.generation) < generations:
        g = int(state.generation)
        U = host(cma_ask(state, jax.random.fold_in(key, g), population=population))
        if g == 0 and mean is not None:
            U = U.copy()
            U[-1] = u0  # the start competes: the search never ends worse than it began
        costs = host(population_cost(space.params(U, base), objective)[0])
        state = host(cma_tell(state, U, costs))
        history.append(float(state.best_cost))
        if path is not None:
            _save_state(path, state, history)
        if progress is not None:
            progress(g + 1, history[-1])
    u = np.asarray(state.best_u)
    return SearchResult(u, space.values(u), float(state.best_cost),
                        tuple(history), state)


def refine(objective: Objective, space: SearchSpace, base: dict[str, DriverParams], start,
           *, max_iter: int = 50, ftol: float = 1e-7, progress: Callable | None = None
           ) -> Refinement:
    """Bounded Levenberg-Marquardt on the weighted residuals of eq. 13 from ``start``
    (values ``x`` of the free parameters, ``(p,)``), with the exact Jacobian
    (``population_residuals``); see ``levenberg_marquardt`` for the steps and the
    stopping rules. The covariance of the result is ``covariance`` at the solution,
    in parameter units (``J dx/du`` undone)."""
    x0 = np.asarray(start, float)
    space.check_inside(x0)

    seen = {}  # predictions by candidate, to return the final one's

    pick = space.jacobian_columns(base)

    def residuals(U):
        r, J, ok, deltas = population_residuals(space.params(U, base), objective)
        for k, u in enumerate(U):
            seen[u.tobytes()] = {n: np.asarray(d[k]) for n, d in deltas.items()}
        return np.asarray(r), np.asarray(J)[:, :, pick] * space.scale(U)[:, None, :], \
            np.asarray(ok)

    u, r, J, cost, its, evals, reason, cost0 = levenberg_marquardt(
        residuals, space.coordinates(x0), max_iter=max_iter, ftol=ftol, progress=progress)
    Jx = J / space.scale(u)
    # The rows of trials that do not count are zeros: not samples.
    rows = np.concatenate([np.full(objective.windows[n][1] - objective.windows[n][0],
                                   float(objective.weights[n]) > 0) for n in objective.names])
    return Refinement(u, space.values(u), cost, cost0, its, evals, reason, J,
                      covariance(Jx[rows], r[rows]), seen[u.tobytes()])
