"""jaxdriver: the Nash & Cole driver steering model with human sensory dynamics in JAX."""

import os
import re

# CPU threads. jaxlib's LAPACK calls (LU solves) go to scipy's OpenBLAS, whose idle
# worker threads spin: with them one busy process kept both cores busy, and two JAX
# devices or processes ran no faster than one. Single-threaded OpenBLAS and Eigen
# kernels, and one JAX device per core instead (a population is split over the
# devices, simulate.map_population): per population member, benchmarks/forward.py
# went from 1.36 s to 0.78 s on two cores. Each is set only
# where the user has not chosen otherwise, and must come before OpenBLAS and the JAX
# backend start (import jaxdriver before scipy to get the OpenBLAS setting). Under
# jax 0.6's CPU runtime a large matrix product still uses both cores whatever the Eigen
# flag says, so on product-bound work two devices gain less (README, Performance).
# The runtime without thunks (--xla_cpu_use_thunk_runtime=false) is refused: under jax
# 0.6.2 it got the whole-experiment predictions wrong (a population of 4 on the 14
# trials: the trials with a target flagged failed, or finite garbage flagged good, on one
# device; on two every trial; with or without jaxdriver.blas) while small programs (a
# DARE, solves, transforms) came out right. It was slower too (a population on two
# devices 171 against 120 ms a member before the blas products, 394 against 330 with).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
_flags = os.environ.get("XLA_FLAGS", "")
if re.search(r"xla_cpu_use_thunk_runtime=(false|0)\b", _flags, re.IGNORECASE):
    raise RuntimeError("jaxdriver: XLA_FLAGS sets --xla_cpu_use_thunk_runtime=false, under "
                       "which XLA's CPU runtime computes wrong predictions; remove that flag")
if "xla_cpu_multi_thread_eigen" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402

# The model is ill-conditioned in float32 (Riccati solves at n ~ 200): float64 always.
jax.config.update("jax_enable_x64", True)
if ("xla_force_host_platform_device_count" not in _flags
        and "JAX_NUM_CPU_DEVICES" not in os.environ):
    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # the backend is already running: keep its devices
        pass

from jaxdriver.boxjenkins import (  # noqa: E402
    BoxJenkinsModel,
    fit_box_jenkins,
    fit_box_jenkins_delays,
    fit_trial,
    prewhiten_filter,
)
from jaxdriver.experiment import (  # noqa: E402
    PARAM_NAMES,
    SEARCH_BOUNDS,
    TABLE5,
    TRIALS,
    VEHICLES,
    DriverParams,
    Experiment,
    TrialData,
    TrialSpec,
    Vehicle,
)
from jaxdriver.io import InputError, load_experiment, load_params  # noqa: E402
from jaxdriver.metrics import vaf  # noqa: E402
from jaxdriver.riccati import kalman_gain, lqr_gain, solve_dare  # noqa: E402
from jaxdriver.simulate import (  # noqa: E402
    generate_experiment,
    map_population,
    noise_rms,
    predict,
    predict_experiment,
    predict_population,
    predict_table,
    prepare,
    simulate_noisy,
)

__all__ = [
    "PARAM_NAMES",
    "SEARCH_BOUNDS",
    "TABLE5",
    "TRIALS",
    "VEHICLES",
    "BoxJenkinsModel",
    "DriverParams",
    "Experiment",
    "InputError",
    "TrialData",
    "TrialSpec",
    "Vehicle",
    "fit_box_jenkins",
    "fit_box_jenkins_delays",
    "fit_trial",
    "generate_experiment",
    "kalman_gain",
    "load_experiment",
    "load_params",
    "lqr_gain",
    "map_population",
    "noise_rms",
    "predict",
    "predict_experiment",
    "predict_population",
    "predict_table",
    "prepare",
    "prewhiten_filter",
    "simulate_noisy",
    "solve_dare",
    "vaf",
]
