"""Shared test fixtures: trials, parameter sets, forcing, and the jaxdriver objects."""

import dataclasses
import functools
import shutil

import dense_reference as ref
import jax
import numpy as np

import jaxdriver  # noqa: F401  (float64)
from jaxdriver.closedloop import noise_rms, predict, trial_signals
from jaxdriver.experiment import (
    PARAM_NAMES,
    SEARCH_BOUNDS,
    TABLE5,
    TRIALS,
    DriverParams,
    params_for_vehicle,
)
from jaxdriver.plant import Conditions, TrialKind

TS = 0.01

# A second on-grid parameter set: visual delay longer than vestibular (the other lag
# line), shorter preview, other target shift and gains.
OTHER = {
    "q_delta": {"fast": 0.3, "slow": 0.05},
    "V_a": 0.8,
    "V_w": 0.05,
    "V_p": 0.6,
    "W": 0.5,
    "tau_vi": 0.25,
    "tau_ve": 0.12,
    "T_t": {"fast": 0.0, "slow": -0.3},
    "T_p": 0.5,
    "w_nm": 15.0,
    "z_nm": 0.4,
}

predict_jit = jax.jit(predict, static_argnums=(3, 4))
noise_rms_jit = jax.jit(noise_rms, static_argnums=(2, 3))


def rel(a, b):
    """Largest difference relative to the largest entry of the reference ``b``."""
    return np.abs(np.asarray(a) - b).max() / np.abs(b).max()


def resolved(table, trial):
    return params_for_vehicle(table, TRIALS[trial].vehicle_name)


@functools.lru_cache(maxsize=None)
def forcing(trial: str, n: int, seed: int = 0) -> dict:
    spec = TRIALS[trial]
    rng = np.random.default_rng(seed)
    return ref.generate_forcing(rng, spec.W_t, spec.W_v, spec.W_w, spec.vehicle.U, n, TS)


def setup(trial: str, n: int, table=TABLE5, seed: int = 0, bounds=None):
    """(params, conditions, signals, kind) of a trial, as jaxdriver takes them."""
    spec = TRIALS[trial]
    s = forcing(trial, n, seed)
    cond = Conditions.of(spec)
    kind = TrialKind.of(spec, TS, bounds)
    sig = trial_signals(cond, kind, s["f_t"], s["f_v"], s["f_v_dot"], s["f_w"], TS)
    p = DriverParams.make(**resolved(table, trial))
    return p, cond, sig, kind


def reference_args(trial: str, table=TABLE5):
    spec = TRIALS[trial]
    veh = dataclasses.asdict(spec.vehicle)
    return resolved(table, trial), veh, spec.W_t, spec.W_v, spec.W_w, spec.preview


def random_params(n, seed):
    """n parameter sets drawn across the search box (noise amplitudes and the cost
    weight log-uniformly)."""
    rng = np.random.default_rng(seed)
    vals = {k: rng.uniform(*SEARCH_BOUNDS[k], size=n) for k in PARAM_NAMES}
    for k in ("q_delta", "V_a", "V_w", "V_p", "W"):  # log-uniform scales
        lo, hi = SEARCH_BOUNDS[k]
        vals[k] = np.exp(rng.uniform(np.log(lo), np.log(hi), size=n))
    return DriverParams.make(**vals)


def copy_experiment(src, dst):
    shutil.copytree(src, dst)
    return dst


def edit_csv(path, fn):
    """Rewrite the CSV at ``path`` as ``fn(lines)``."""
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")
