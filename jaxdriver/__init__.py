"""jaxdriver: the Nash & Cole driver steering model with human sensory dynamics in JAX."""

import jax

# The model is ill-conditioned in float32 (Riccati solves at n ~ 200): float64 always.
jax.config.update("jax_enable_x64", True)

from jaxdriver.experiment import (
    PARAM_NAMES,
    SEARCH_BOUNDS,
    TABLE5,
    TRIALS,
    VEHICLES,
    DriverParams,
    TrialSpec,
    Vehicle,
)
from jaxdriver.metrics import vaf

__all__ = [
    "PARAM_NAMES",
    "SEARCH_BOUNDS",
    "TABLE5",
    "TRIALS",
    "VEHICLES",
    "DriverParams",
    "TrialSpec",
    "Vehicle",
    "vaf",
]
