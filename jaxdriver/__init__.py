"""jaxdriver: the Nash & Cole driver steering model with human sensory dynamics in JAX."""

import os

# Single-threaded Eigen kernels: at these matrix sizes (n ~ 100-200) threads inside
# each op gained nothing measurable and made timings noisier. Set before the backend
# starts, and only where the user has not chosen otherwise.
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_cpu_multi_thread_eigen" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402

# The model is ill-conditioned in float32 (Riccati solves at n ~ 200): float64 always.
jax.config.update("jax_enable_x64", True)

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
