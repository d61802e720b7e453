"""The identification procedure of paper §4.2 and Table 3, for one driver.

Steps (each a CMA-ES ``search`` from the step's start, then ``refine``):

1. trials without preview, ``T_t = 0``, ``T_p = 0.1 s``, the other nine free;
   then ``W`` is scaled by the noise ratio (measured ``RMS(d_exp - d_sim)`` over the
   modelled ``noise_rms``, averaged over the step's trials);
2. the same trials, ``W`` held, the other eight free;
3. trials with preview, ``V_p``, ``T_p`` and the slow vehicle's ``T_t`` free
   (``T_t = 0`` for the fast vehicle), the rest held;
4. all trials, all free but ``T_t``, ``T_p`` and ``W``.

Then a **separate** set per trial: refinement alone from the single set, with
``T_p``, ``T_t`` and ``W`` held. Steps whose trials the experiment lacks are skipped.
Re-identifying a known driver (``Options.refine_only``) replaces the steps by one
refinement of all parameters but ``W`` over every trial (``REFINE_STEPS``).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from collections.abc import Callable

import jax
import numpy as np

from jaxdriver import identify
from jaxdriver.closedloop import noise_rms
from jaxdriver.experiment import NO_PREVIEW_T_P, PARAM_NAMES, DriverParams, Experiment
from jaxdriver.metrics import ID_WINDOW, window_mask
from jaxdriver.plant import FAST, Strategy
from jaxdriver.simulate import prepare

NO_PREVIEW_TRIALS = ("A1", "A3", "A4", "A5", "A6", "A8", "A10", "A11", "A12", "A13")
PREVIEW_TRIALS = ("A2", "A7", "A9", "A14")
SEPARATE_HELD = ("T_p", "T_t", "W")


@dataclasses.dataclass(frozen=True)
class Step:
    """One step of Table 3: the trials it fits, the parameters it frees, and values
    it sets before it starts (``hold``: name -> value)."""

    name: str
    trials: tuple[str, ...]
    free: tuple[str, ...]
    hold: tuple[tuple[str, float], ...] = ()


def _all_but(*held):
    return tuple(n for n in PARAM_NAMES if n not in held)


PAPER_STEPS = (
    Step("1", NO_PREVIEW_TRIALS, _all_but("T_t", "T_p"),
         hold=(("T_t", 0.0), ("T_p", NO_PREVIEW_T_P))),
    Step("2", NO_PREVIEW_TRIALS, _all_but("T_t", "T_p", "W")),
    Step("3", PREVIEW_TRIALS, ("V_p", "T_t", "T_p")),
    Step("4", NO_PREVIEW_TRIALS + PREVIEW_TRIALS, _all_but("T_t", "T_p", "W")),
)
# Re-identification of a known driver (``Options.refine_only``): one refinement of
# every parameter but W over every trial, from the start given.
REFINE_STEPS = (Step("all", NO_PREVIEW_TRIALS + PREVIEW_TRIALS, _all_but("W")),)


@dataclasses.dataclass(frozen=True)
class Options:
    """Sizes of the procedure: CMA-ES ``population`` and ``generations`` per step,
    its step size ``sigma`` (in the unit box: 0.3 from the box's centre in the first
    step, ``later_sigma`` around the previous step's values afterwards), the
    refinement's ``max_iter``, ``refine_only`` (skip every search: a start is
    refined step by step, the everyday case of a known driver), the cost ``window``
    (s) and the estimator's ``strategy`` (`plant.FAST`; `plant.LEAN` compiles in about
    half the time, and its Levenberg-Marquardt iterations run up to ~1.7x longer)."""

    population: int = 16
    generations: int = 40
    sigma: float = 0.3
    later_sigma: float = 0.1
    max_iter: int = 30
    refine_only: bool = False
    window: tuple[float, float] = ID_WINDOW
    strategy: Strategy = FAST


def _table(params: dict[str, DriverParams]) -> dict:
    """Parameter-file form: shared values as numbers, per-vehicle ones as objects."""
    out = {}
    for name in PARAM_NAMES:
        vals = {v: float(getattr(p, name)) for v, p in params.items()}
        out[name] = vals if len(set(vals.values())) > 1 or name in ("q_delta", "T_t") else \
            next(iter(vals.values()))
    return out


def _params(table: dict, vehicles) -> dict[str, DriverParams]:
    return {v: DriverParams.make(**{n: (table[n][v] if isinstance(table[n], dict)
                                        else table[n]) for n in PARAM_NAMES})
            for v in vehicles}


_noise_rms = jax.jit(noise_rms, static_argnums=(2, 3))


def noise_levels(params, experiment: Experiment, deltas: dict, window=ID_WINDOW) -> dict:
    """Per trial, over ``window``: the measured noise ``RMS(d_exp - d_sim)``, the modelled
    ``noise_rms`` (MODEL.md §9), their ratio, and ``RMS(d_exp)`` (paper §5.4, Fig. 9).
    ``params``: vehicle name -> `DriverParams`; ``deltas``: trial name -> ``d_sim``."""
    prepared = prepare(experiment)
    out = {}
    for g in prepared.groups:
        for i, name in enumerate(g.names):
            cond = jax.tree.map(lambda x, i=i: x[i], g.cond)
            model, ok = _noise_rms(params[g.vehicles[i]], cond, g.kind, experiment.Ts)
            if not bool(ok) or float(model) <= 0:
                raise ValueError(f"trial {name}: the modelled noise has no stationary RMS")
            mask = window_mask(experiment.time(name), window)
            d = experiment.trials[name].delta[mask]
            measured = float(np.sqrt(np.mean((d - np.asarray(deltas[name])[mask]) ** 2)))
            out[name] = {"measured_rms": measured, "modelled_rms": float(model),
                         "ratio": measured / float(model),
                         "delta_rms": float(np.sqrt(np.mean(d**2)))}
    return out


def noise_ratio(params, experiment: Experiment, deltas: dict, window=ID_WINDOW) -> float:
    """Mean over trials of measured ``RMS(d_exp - d_sim)`` (over ``window``) divided
    by the modelled ``noise_rms`` (§4.2): the factor step 1 scales ``W`` by."""
    levels = noise_levels(params, experiment, deltas, window)
    return float(np.mean([v["ratio"] for v in levels.values()]))


def _subset(experiment: Experiment, names) -> Experiment:
    return Experiment(experiment.Ts, {n: experiment.trials[n] for n in names})


def run_step(objective: identify.Objective, params, step: Step, *, key, options: Options,
             identified=(), fixed_per_vehicle=None, checkpoint=None,
             log: Callable = lambda msg: None):
    """One step: search (unless ``options.refine_only``) and refine the free
    parameters of ``step``, starting from ``params``, on ``objective`` weighted onto
    the step's trials (``Objective.for_trials``: one compiled program for every step).

    Per-vehicle parameters are free for the vehicles of the step's trials. The
    search's mean starts at the box's centre for a parameter not in ``identified``
    and at its value in ``params`` otherwise, with step size ``options.sigma`` if any
    free parameter is new and ``options.later_sigma`` if none is. Returns ``(record,
    params, refinement)``: a JSON-able record (values, standard errors, correlation,
    cost, evaluations, seconds) and ``params`` with the step's values."""
    t0 = time.perf_counter()
    objective = objective.for_trials(step.trials)
    vehicle = {n: v for g in objective.prepared.groups for n, v in zip(g.names, g.vehicles)}
    space = identify.SearchSpace.of(step.free, {vehicle[n] for n in step.trials},
                                    fixed_per_vehicle=fixed_per_vehicle)
    start = np.clip(space.read(params), *np.array(space.bounds).T)
    record = {"trials": list(step.trials), "free": list(space.labels)}
    if not options.refine_only:
        known = np.array([n in identified for n, _ in space.columns])
        centre = space.values(np.full(space.size, 0.5))
        found = identify.search(
            objective, space, params, key=key, population=options.population,
            generations=options.generations, mean=np.where(known, start, centre),
            sigma=options.later_sigma if known.all() else options.sigma,
            checkpoint=checkpoint,
            progress=lambda g, c: log(f"step {step.name}: generation {g}/"
                                      f"{options.generations}, best cost {c:.4g}, "
                                      f"{time.perf_counter() - t0:.0f} s"))
        record["search"] = {"cost": found.cost, "evaluations":
                            options.population * options.generations}
        start = found.x
    res = identify.refine(objective, space, params, start, max_iter=options.max_iter,
                          progress=lambda i, c: log(f"step {step.name}: refinement "
                                                    f"iteration {i}, cost {c:.4g}, "
                                                    f"{time.perf_counter() - t0:.0f} s"))
    record.update(
        values=dict(zip(space.labels, res.x.tolist())),
        standard_errors=dict(zip(space.labels, res.standard_errors.tolist())),
        correlation=res.correlation.tolist(), cost=res.cost, start_cost=res.start_cost,
        refinement={"iterations": res.iterations, "evaluations": res.evaluations,
                    "stopped": res.reason},
        seconds=time.perf_counter() - t0)
    return record, space.params(res.u, params), res


def _save(path: pathlib.Path, obj, deltas: dict) -> None:
    """A finished stage: its record (JSON) and its predictions (``.npz`` beside it),
    the predictions first, each file atomically, so a kill leaves whole files."""
    tmp = path.with_name(path.name + ".npz.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **deltas)
    tmp.replace(path.with_suffix(".npz"))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


def _load(path: pathlib.Path):
    if not path.exists():
        return None, None
    with np.load(path.with_suffix(".npz")) as data:
        deltas = {k: data[k] for k in data.files}
    return json.loads(path.read_text()), deltas


def identify_driver(experiment: Experiment, noise_models: dict, start: dict, *, key,
                    options: Options = Options(), steps=None, separate: bool = True,
                    fixed_W: float | None = None, checkpoint_dir=None,
                    log: Callable = lambda msg: None) -> dict:
    """The whole procedure for one driver's ``experiment`` (§4.2, Table 3).

    ``noise_models[name]``: each trial's Box-Jenkins model (its ``C, D`` weight eq. 13).
    ``start``: a parameter table (values or per-vehicle objects) giving the values
    of the parameters a step holds before any step has identified them (the searches
    start from the box's centre for parameters no step has identified yet).
    ``steps``: default ``PAPER_STEPS`` (Table 3; step 1 sets ``T_t = 0``,
    ``T_p = 0.1 s``), or ``REFINE_STEPS`` with ``options.refine_only``. ``fixed_W``: hold ``W`` at this value throughout (the
    averaged-data identification) instead of freeing it in step 1 and scaling it.
    ``checkpoint_dir``: every finished step (and every search generation) is written
    there, and a run with the same arguments continues from what it finds.

    Returns ``(result, predictions)``: ``result`` a JSON-able dict with ``params``
    (the single set, parameter-file form), ``steps`` (per step its record, see
    ``run_step``), ``noise_ratio``, ``noise`` (per trial `noise_levels` of the single
    set, when a step fits every trial), ``separate`` (per trial its record and set) and
    ``seconds``; ``predictions`` the ``delta_sim`` of each trial by the single set
    (``"single"``, from the last step that fits every trial, else None) and by its
    separate set (``"separate"``).
    """
    t0 = time.perf_counter()
    if steps is None:
        steps = REFINE_STEPS if options.refine_only else PAPER_STEPS
    objective = identify.make_objective(experiment, noise_models, window=options.window,
                                        strategy=options.strategy)
    ckpt = None if checkpoint_dir is None else pathlib.Path(checkpoint_dir)
    if ckpt is not None:
        ckpt.mkdir(parents=True, exist_ok=True)
    vehicles = sorted({t.spec.vehicle_name for t in experiment.trials.values()})
    params = _params(start, vehicles)
    if fixed_W is not None:
        params = {v: p.replace(W=fixed_W) for v, p in params.items()}
    out = {"steps": {}, "noise_ratio": None}
    predictions = {"single": None, "separate": {}}
    identified: set[str] = set()
    for i, step in enumerate(steps):
        trials = [n for n in step.trials if n in experiment.trials]
        if not trials:
            log(f"step {step.name}: skipped, the experiment has none of its trials")
            continue
        free = tuple(n for n in step.free if not (fixed_W is not None and n == "W"))
        params = {v: p.replace(**dict(step.hold)) for v, p in params.items()}
        path = None if ckpt is None else ckpt / f"step{step.name}.json"
        saved, deltas = (None, None) if path is None else _load(path)
        if saved is not None:
            log(f"step {step.name}: finished before, reused")
            record, params = saved["record"], _params(saved["params"], vehicles)
        else:
            record, params, res = run_step(
                objective, params, Step(step.name, tuple(trials), free),
                key=jax.random.fold_in(key, i), options=options, identified=identified,
                fixed_per_vehicle={"T_t": ("fast",)},
                checkpoint=None if ckpt is None else ckpt / f"step{step.name}_search.npz",
                log=log)
            if step.name == "1" and fixed_W is None:
                sub = _subset(experiment, trials)
                ratio = noise_ratio(params, sub, res.deltas, options.window)
                record["noise_ratio"] = ratio
                record["W_before"] = float(next(iter(params.values())).W)
                params = {v: p.replace(W=p.W * ratio) for v, p in params.items()}
            deltas = res.deltas
            if path is not None:
                _save(path, {"record": record, "params": _table(params)}, deltas)
        if "noise_ratio" in record:
            out["noise_ratio"] = record["noise_ratio"]
        out["steps"][step.name] = record
        identified.update(free)
        if set(trials) == set(experiment.trials):
            predictions["single"] = deltas
        log(f"step {step.name}: cost {record['cost']:.4g} ({record['seconds']:.0f} s)")
    single = _table(params)
    out["params"] = single
    if predictions["single"] is not None:
        out["noise"] = noise_levels(params, experiment, predictions["single"], options.window)
    out["separate"] = {}
    if separate:
        sep_options = dataclasses.replace(options, refine_only=True)
        for name, trial in experiment.trials.items():
            path = None if ckpt is None else ckpt / f"separate_{name}.json"
            saved, deltas = (None, None) if path is None else _load(path)
            if saved is None:
                free = tuple(n for n in PARAM_NAMES if n not in SEPARATE_HELD)
                v = trial.spec.vehicle_name
                record, fitted, res = run_step(
                    objective, params, Step(name, (name,), free),
                    key=key, options=sep_options, identified=PARAM_NAMES, log=log)
                saved, deltas = {"record": record, "params": _table({v: fitted[v]})}, res.deltas
                if path is not None:
                    _save(path, saved, deltas)
            out["separate"][name] = saved
            predictions["separate"][name] = deltas[name]
    out["seconds"] = time.perf_counter() - t0
    return out, predictions
