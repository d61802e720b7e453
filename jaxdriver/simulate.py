"""Whole experiments (MODEL.md §8, §10): trials grouped by static structure into a
``PreparedExperiment``, the prediction of every trial for one parameter set, its
Jacobian by forward mode, and synthetic experiments. The closed loop of one trial is
``closedloop.py``; populations over the devices are ``population.py``."""

from __future__ import annotations

import functools
import operator

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxdriver.closedloop import (
    Prediction,
    TrialSignals,
    closed_loop,
    command_response,
    estimator,
    fft_length,
    predict,
    simulate_noisy,
    trial_signals,
)
from jaxdriver.experiment import (
    PARAM_NAMES,
    PER_VEHICLE,
    SEARCH_BOUNDS,
    TRIALS,
    DriverParams,
    Experiment,
    TrialData,
    params_for_vehicle,
)
from jaxdriver.forcing import generate_forcing
from jaxdriver.plant import LEAN, Conditions, Strategy, TrialKind

# ---------------------------------------------------------------------------
# Whole experiments: trials of one kind are stacked; their estimators run one after the
# other (lax.map), their closed loops together (vmap). The estimator is not vmapped: a
# vmapped cond runs both branches, and the filter's steps over the relative delay
# (lqg.filter_covariance) would then all run for every member.


class TrialGroup(eqx.Module):
    """Trials sharing static structure (kind, length), stacked along axis 0."""

    kind: TrialKind = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    vehicles: tuple[str, ...] = eqx.field(static=True)
    cond: Conditions
    sig: TrialSignals


class PreparedExperiment(eqx.Module):
    """An experiment as arrays, ready for repeated predictions (one compile per kind)."""

    Ts: float = eqx.field(static=True)
    groups: tuple[TrialGroup, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for g in self.groups for n in g.names)

    @property
    def vehicles(self) -> tuple[str, ...]:
        return tuple(sorted({v for g in self.groups for v in g.vehicles}))


def prepare(experiment: Experiment, *, bounds: dict | None = None,
            strategy: Strategy = LEAN) -> PreparedExperiment:
    """Group an experiment's trials by static structure; sizes come from ``bounds``
    (default: the identification search box), so one compiled prediction serves every
    parameter set inside them. ``strategy`` trades the estimator's run time against its
    compile time (``plant.Strategy``): ``LEAN``, the default, compiles in less than
    half the time; ``FAST`` runs up to ~1.6x faster, for long runs (the
    identification's default). The results are the same to rounding."""
    Ts = experiment.Ts
    buckets: dict = {}
    for name, trial in experiment.trials.items():
        kind = TrialKind.of(trial.spec, Ts, bounds, strategy)
        buckets.setdefault((kind, trial.n_samples), []).append((name, trial))
    groups = []
    for (kind, _), members in buckets.items():
        conds = [Conditions.of(t.spec) for _, t in members]
        sigs = [trial_signals(c, kind, t.f_t, t.f_v, t.f_v_dot, t.f_w, Ts)
                for c, (_, t) in zip(conds, members)]
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
        groups.append(TrialGroup(kind, tuple(n for n, _ in members),
                                 tuple(t.spec.vehicle_name for _, t in members),
                                 stack(conds), stack(sigs)))
    return PreparedExperiment(Ts, tuple(groups))


def params_by_vehicle(table: dict, vehicles) -> dict[str, DriverParams]:
    """Resolve a parameter table (values or per-vehicle objects) for each vehicle."""
    return {v: DriverParams.make(**params_for_vehicle(table, v)) for v in vehicles}


@jax.jit
def predict_experiment(params: dict[str, DriverParams], prepared: PreparedExperiment,
                       active: dict | None = None) -> dict[str, Prediction]:
    """``delta_sim`` of every trial; ``params`` maps vehicle name to parameters.

    Compiled once per ``prepared``'s structure (its arrays are arguments, not
    constants). Pure in ``params``: vmap (over a population axis of the fields), grad
    and jvp apply. ``active`` (trial name -> bool, data): a trial marked False skips
    its estimator and closed loop (a ``cond``; under vmap over members both branches
    run) and comes back as zeros with ``ok = False``; default every trial.
    """
    Ts = prepared.Ts
    out = {}
    responses = {}  # (vehicle, N, L): the world's command responses, once per vehicle
    for g in prepared.groups:
        N = g.sig.f_t.shape[1]
        L = fft_length(N, g.kind)
        for i, v in enumerate(g.vehicles):
            if (v, N, L) not in responses:
                cond_i = jax.tree.map(operator.itemgetter(i), g.cond)
                responses[v, N, L] = command_response(cond_i, params[v].w_nm, params[v].z_nm,
                                                      N, L, Ts)
        p = jax.tree.map(lambda *a: jnp.stack(a), *(params[v] for v in g.vehicles))
        h = jnp.stack([responses[v, N, L] for v in g.vehicles])
        loop = functools.partial(closed_loop, kind=g.kind, Ts=Ts)
        if active is None:
            est = jax.lax.map(lambda a, kind=g.kind: estimator(*a, kind, Ts),
                              (p, g.cond, g.sig))
            pred = jax.vmap(loop)(g.sig, h_spectra=h, est=est)
        else:  # the conds about double the compile: only where trials are left out
            on = jnp.stack([jnp.asarray(active[n], bool) for n in g.names])

            def predict_one(a, kind=g.kind):
                p_i, c_i, s_i, h_i, on_i = a
                run = lambda: loop(s_i, h_spectra=h_i, est=estimator(p_i, c_i, s_i, kind, Ts))
                skip = lambda: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                                            jax.eval_shape(run))
                return jax.lax.cond(on_i, run, skip)

            pred = jax.lax.map(predict_one, (p, g.cond, g.sig, h, on))
        for i, name in enumerate(g.names):
            out[name] = jax.tree.map(operator.itemgetter(i), pred)
    return out


def parameter_columns(vehicles, free=PARAM_NAMES) -> tuple[tuple[str, str | None], ...]:
    """The columns of ``prediction_jacobian``: ``(name, vehicle)`` for each free
    parameter, in ``free``'s order; a parameter identified per vehicle (``PER_VEHICLE``)
    has one column per vehicle, the others one column (``vehicle = None``) that moves
    every vehicle's value together."""
    unknown = [n for n in free if n not in PARAM_NAMES]
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; known: "
                         + ", ".join(PARAM_NAMES))
    return tuple((n, v) for n in free
                 for v in (sorted(vehicles) if n in PER_VEHICLE else [None]))


@functools.partial(jax.jit, static_argnames=("free",))
def prediction_jacobian(params: dict[str, DriverParams], prepared: PreparedExperiment,
                        active: dict | None = None, *, free: tuple[str, ...] = PARAM_NAMES):
    """``delta_sim`` of every trial and its Jacobian ``d delta_sim / d theta``.

    ``theta`` are the ``parameter_columns(params, free)`` (shared parameters move every
    vehicle's value). Forward mode: one primal evaluation and one tangent per free
    parameter, batched against it, so each switch and while loop of the model runs
    only the member's own branch. A tangent moves that parameter of every vehicle
    together: a trial sees only its own vehicle's, so the tangent is the column of a
    shared parameter and, on the vehicle's own trials, of a per-vehicle one (zero on
    the other vehicle's). The gradient of a scalar ``c(delta_sim)`` is ``J' dc/d delta``.

    Returns ``(predictions, jacobians)``: ``predictions`` as ``predict_experiment``'s,
    ``jacobians[name]`` shaped ``(N, n_columns)``, zero where the trial's prediction
    failed (``ok`` False). ``active``: as ``predict_experiment``'s.
    """
    columns = parameter_columns(params, free)
    names = tuple(dict.fromkeys(n for n, _ in columns))  # free's order, each once

    def basis(name):  # the tangent of ``name``, every vehicle's value
        return {u: jax.tree.map(jnp.zeros_like, p)._replace(
            **{name: jnp.ones_like(getattr(p, name))}) for u, p in params.items()}

    tangents = jax.tree.map(lambda *x: jnp.stack(x), *(basis(n) for n in names))

    def deltas(q):
        preds = predict_experiment(q, prepared, active)
        return {k: v.delta for k, v in preds.items()}, preds

    def push(t):
        _, dy, preds = jax.jvp(deltas, (params,), (t,), has_aux=True)
        return preds, dy

    preds, jac = jax.vmap(push, out_axes=(None, -1))(tangents)
    take = np.array([names.index(n) for n, _ in columns])
    out = {}
    for g in prepared.groups:
        for trial, own in zip(g.names, g.vehicles):
            seen = np.array([v in (None, own) for _, v in columns])
            out[trial] = jnp.where(preds[trial].ok & seen, jac[trial][:, take], 0.0)
    return preds, out


def predict_table(table: dict, experiment: Experiment) -> dict[str, Prediction]:
    """``delta_sim`` of every trial for one parameter table (values or per-vehicle
    objects), with array sizes that hold exactly these values."""
    prepared = prepare(experiment, bounds=_bounds_covering(table, experiment))
    params = params_by_vehicle(table, prepared.vehicles)
    return predict_experiment(params, prepared)


def generate_experiment(table: dict, *, trials=None, seed: int = 0, duration: float = 120.0,
                        Ts: float = 0.01, noise: bool = True,
                        noise_seed: int | None = None) -> Experiment:
    """A synthetic experiment: Table 2 forcing drawn from ``seed`` and steering from the
    model with parameters ``table``, with driver noise (default) drawn from
    ``noise_seed`` (default ``seed``). Drivers given one ``seed`` and their own
    ``noise_seed`` drive the same forcing, as the paper's did (its averaged data)."""
    names = list(TRIALS) if trials is None else list(trials)
    unknown = [n for n in names if n not in TRIALS]
    if unknown:
        raise ValueError(f"unknown trial(s) {', '.join(unknown)}; known: A1..A14")
    n_samples = round(duration / Ts)
    if n_samples < 2:
        raise ValueError(f"duration {duration} s is shorter than two samples at Ts={Ts}")
    key = jax.random.PRNGKey(seed)
    out = {}
    for name in names:
        spec = TRIALS[name]
        k_force, _ = jax.random.split(jax.random.fold_in(key, int(name[1:])))
        f = generate_forcing(k_force, spec, n_samples, Ts)
        out[name] = TrialData(spec, *(np.asarray(x) for x in (f.f_t, f.f_v, f.f_w, f.f_v_dot)))
    experiment = Experiment(Ts, out)
    prepared = prepare(experiment, bounds=_bounds_covering(table, experiment))
    params = params_by_vehicle(table, prepared.vehicles)
    for g in prepared.groups:
        for i, name in enumerate(g.names):
            cond, sig = jax.tree.map(operator.itemgetter(i), (g.cond, g.sig))
            p = params[g.vehicles[i]]
            if noise:
                k_noise = jax.random.fold_in(
                    jax.random.PRNGKey(seed if noise_seed is None else noise_seed),
                    1000 + int(name[1:]))
                pred = _simulate_noisy_jit(p, cond, sig, g.kind, Ts, k_noise)
            else:
                pred = _predict_jit(p, cond, sig, g.kind, Ts)
            if not bool(pred.ok):
                raise ValueError(f"trial {name}: the driver model has no stabilising solution "
                                 "for these parameters")
            out[name].delta = np.asarray(pred.delta)
    return experiment


_predict_jit = jax.jit(predict, static_argnums=(3, 4))
_simulate_noisy_jit = jax.jit(simulate_noisy, static_argnums=(3, 4))


def _bounds_covering(table: dict, experiment: Experiment) -> dict:
    """The default search box, widened to hold the given parameter values."""
    bounds = dict(SEARCH_BOUNDS)
    vehicles = {t.spec.vehicle_name for t in experiment.trials.values()}
    for v in vehicles:
        for name, value in params_for_vehicle(table, v).items():
            lo, hi = bounds[name]
            bounds[name] = (min(lo, value), max(hi, value))
    return bounds
