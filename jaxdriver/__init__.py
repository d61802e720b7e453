"""jaxdriver: the Nash & Cole driver steering model with human sensory dynamics in JAX."""

import jax

# The model is ill-conditioned in float32 (Riccati solves at n ~ 200): float64 always.
# This is the one setting the import makes; threads and devices are configure_cpu's.
jax.config.update("jax_enable_x64", True)

from jaxdriver.boxjenkins import (
    BoxJenkinsModel,
    fit_box_jenkins,
    fit_box_jenkins_delays,
    fit_trial,
    prewhiten_filter,
)
from jaxdriver.closedloop import noise_rms, predict, simulate_noisy
from jaxdriver.cpu import configure_cpu, usable_cpus
from jaxdriver.experiment import (
    PARAM_NAMES,
    PER_VEHICLE,
    SEARCH_BOUNDS,
    SYNTHETIC_DRIVERS,
    TABLE5,
    TRIALS,
    VEHICLES,
    DriverParams,
    Experiment,
    TrialData,
    TrialSpec,
    Vehicle,
)
from jaxdriver.identify import (
    Objective,
    SearchSpace,
    make_objective,
    population_cost,
    population_residuals,
    refine,
    search,
)
from jaxdriver.io import InputError, load_experiment, load_params
from jaxdriver.metrics import vaf
from jaxdriver.plant import FAST, LEAN, Strategy
from jaxdriver.population import jacobian_population, map_population, predict_population
from jaxdriver.procedure import PAPER_STEPS, Options, Step, identify_driver
from jaxdriver.riccati import kalman_gain, lqr_gain, solve_dare
from jaxdriver.simulate import (
    generate_experiment,
    parameter_columns,
    predict_experiment,
    predict_table,
    prediction_jacobian,
    prepare,
)

__all__ = [
    "FAST",
    "LEAN",
    "PAPER_STEPS",
    "PARAM_NAMES",
    "PER_VEHICLE",
    "SEARCH_BOUNDS",
    "SYNTHETIC_DRIVERS",
    "TABLE5",
    "TRIALS",
    "VEHICLES",
    "BoxJenkinsModel",
    "DriverParams",
    "Experiment",
    "InputError",
    "Objective",
    "Options",
    "SearchSpace",
    "Step",
    "Strategy",
    "TrialData",
    "TrialSpec",
    "Vehicle",
    "configure_cpu",
    "fit_box_jenkins",
    "fit_box_jenkins_delays",
    "fit_trial",
    "generate_experiment",
    "identify_driver",
    "jacobian_population",
    "kalman_gain",
    "load_experiment",
    "load_params",
    "lqr_gain",
    "make_objective",
    "map_population",
    "noise_rms",
    "parameter_columns",
    "population_cost",
    "population_residuals",
    "predict",
    "predict_experiment",
    "predict_population",
    "predict_table",
    "prediction_jacobian",
    "prepare",
    "prewhiten_filter",
    "refine",
    "search",
    "simulate_noisy",
    "solve_dare",
    "usable_cpus",
    "vaf",
]
