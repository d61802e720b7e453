"""The experiment of Nash & Cole (2020): vehicles (Table 1), trials (Table 2), the
identified parameters (Table 5) and the physical parameter ranges.

Everything here is plain data; the numerical stages take it as input.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

T_REF = 0.01  # s; noise amplitudes are standard deviations per sample at T_REF (MODEL.md §1)
TS_DEFAULT = 0.01
TRIAL_DURATION = 120.0  # s (§3.3)
NO_PREVIEW_T_P = 0.1  # s; used for trials without preview (§4.2 step 1)

PARAM_NAMES = (
    "q_delta", "V_a", "V_w", "V_p", "W", "tau_vi", "tau_ve", "T_t", "T_p", "w_nm", "z_nm",
)  # fmt: skip
# Parameters identified per vehicle (§4.2); the others are one value for both.
PER_VEHICLE = ("q_delta", "T_t")


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """Single-track vehicle (MODEL.md §2): SI units, cornering stiffnesses in N/rad."""

    m: float
    l_f: float
    l_r: float
    C_f: float
    C_r: float
    I: float
    G: float
    U: float

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"vehicle parameter {f.name} must be a positive number, got {v!r}")


_COMMON = dict(m=650.0, l_f=1.85, l_r=1.65, C_f=100e3, C_r=230e3, I=450.0)
VEHICLES: dict[str, Vehicle] = {
    "fast": Vehicle(**_COMMON, G=150.0, U=40.0),
    "slow": Vehicle(**_COMMON, G=30.0, U=10.0),
}


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """Conditions of one trial (Table 2): forcing amplitudes, vehicle, preview."""

    vehicle: Vehicle
    W_t: float
    W_v: float
    W_w: float
    preview: bool
    vehicle_name: str = "custom"

    def __post_init__(self):
        for name in ("W_t", "W_v", "W_w"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"forcing amplitude {name} must be finite and >= 0, got {v!r}")
        if self.W_t == 0 and self.W_v == 0 and self.W_w == 0:
            raise ValueError("a trial needs at least one non-zero forcing amplitude")

    @property
    def has_target(self) -> bool:
        return self.W_t > 0

    @property
    def uses_preview(self) -> bool:
        """Whether the identified T_p and T_t apply (MODEL.md §5); static structure."""
        return self.preview and self.has_target


def _trial(W_t, W_v, W_w, vehicle, preview):
    return TrialSpec(VEHICLES[vehicle], W_t, W_v, W_w, preview, vehicle)


TRIALS: dict[str, TrialSpec] = {
    "A1": _trial(1.58, 0, 0, "fast", False),
    "A2": _trial(1.58, 0, 0, "fast", True),
    "A3": _trial(0, 1.58, 0, "fast", False),
    "A4": _trial(0, 0, 1.58, "fast", False),
    "A5": _trial(0, 1.11, 1.11, "fast", False),
    "A6": _trial(0.79, 0.79, 0.79, "fast", False),
    "A7": _trial(0.79, 0.79, 0.79, "fast", True),
    "A8": _trial(1.58, 0, 0, "slow", False),
    "A9": _trial(1.58, 0, 0, "slow", True),
    "A10": _trial(0, 1.58, 0, "slow", False),
    "A11": _trial(0, 0, 1.58, "slow", False),
    "A12": _trial(0, 1.11, 1.11, "slow", False),
    "A13": _trial(1.11, 1.11, 1.11, "slow", False),
    "A14": _trial(1.11, 1.11, 1.11, "slow", True),
}


class DriverParams(NamedTuple):
    """The eleven driver parameters (MODEL.md §11) for one vehicle: a pytree of arrays.

    Each field is a scalar for one parameter set or shaped ``(pop,)`` for a population.
    Noise amplitudes are per-sample standard deviations at ``T_REF``.
    """

    q_delta: jnp.ndarray
    V_a: jnp.ndarray
    V_w: jnp.ndarray
    V_p: jnp.ndarray
    W: jnp.ndarray
    tau_vi: jnp.ndarray
    tau_ve: jnp.ndarray
    T_t: jnp.ndarray
    T_p: jnp.ndarray
    w_nm: jnp.ndarray
    z_nm: jnp.ndarray

    def replace(self, **values) -> DriverParams:
        """A copy with some values changed, kept float64 (a weakly typed Python float
        would make jit compile the prediction again)."""
        return self._replace(**{k: jnp.asarray(v, dtype=jnp.float64) for k, v in values.items()})

    @classmethod
    def make(cls, **values) -> DriverParams:
        missing = set(PARAM_NAMES) - set(values)
        if missing:
            raise ValueError(f"missing driver parameters: {sorted(missing)}")
        return cls(**{k: jnp.asarray(values[k], dtype=jnp.float64) for k in PARAM_NAMES})


# Units of the parameters (Table 5; the noise amplitudes per sample at T_REF).
PARAM_UNITS: dict[str, str] = {
    "q_delta": "rad^-2", "V_a": "m/s^2", "V_w": "rad/s", "V_p": "m", "W": "rad",
    "tau_vi": "s", "tau_ve": "s", "T_t": "s", "T_p": "s", "w_nm": "rad/s", "z_nm": "-",
}

# Physical ranges: values outside are rejected at the edges (loaders, CLI).
PHYSICAL_RANGE: dict[str, tuple[float, float]] = {
    "q_delta": (1e-8, 1e6),
    "V_a": (1e-6, 1e3),
    "V_w": (1e-6, 1e3),
    "V_p": (1e-6, 1e3),
    "W": (1e-6, 1e3),
    "tau_vi": (0.0, 1.0),
    "tau_ve": (0.0, 1.0),
    "T_t": (-2.0, 2.0),
    "T_p": (0.0, 3.0),
    "w_nm": (0.1, 200.0),
    "z_nm": (0.01, 10.0),
}

# Default search box of the identification; also sizes the fixed array shapes of a
# population (delay lines, preview register, target shift).
SEARCH_BOUNDS: dict[str, tuple[float, float]] = {
    "q_delta": (1e-3, 10.0),
    "V_a": (1e-3, 10.0),
    "V_w": (1e-4, 1.0),
    "V_p": (1e-2, 10.0),
    "W": (1e-2, 10.0),
    "tau_vi": (0.05, 0.35),
    "tau_ve": (0.05, 0.35),
    "T_t": (-1.0, 0.5),
    "T_p": (0.1, 1.2),
    "w_nm": (2.0, 40.0),
    "z_nm": (0.1, 1.5),
}

# Table 5 (averaged data). T_t is fixed at 0 for the fast vehicle (§4.2 step 3).
TABLE5: dict[str, float | dict[str, float]] = {
    "q_delta": {"fast": 0.13, "slow": 0.087},
    "V_a": 0.46,
    "V_w": 0.033,
    "V_p": 1.1,
    "W": 0.32,
    "tau_vi": 0.16,
    "tau_ve": 0.19,
    "T_t": {"fast": 0.0, "slow": -0.55},
    "T_p": 0.85,
    "w_nm": 10.0,
    "z_nm": 0.54,
}


def check_params(values: dict[str, float]) -> None:
    """Raise ValueError naming the first parameter outside its physical range."""
    for name in PARAM_NAMES:
        v = values[name]
        lo, hi = PHYSICAL_RANGE[name]
        if not (np.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"parameter {name}={v!r} is outside its physical range [{lo}, {hi}]")


def params_for_vehicle(table: dict, vehicle_name: str) -> dict[str, float]:
    """Resolve a parameter table (values or per-vehicle objects) for one vehicle."""
    out = {}
    for name in PARAM_NAMES:
        if name not in table:
            raise ValueError(f"missing parameter {name}")
        v = table[name]
        if isinstance(v, dict):
            if vehicle_name not in v:
                raise ValueError(f"parameter {name} has no value for vehicle {vehicle_name!r}")
            v = v[vehicle_name]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"parameter {name} must be a number, got {v!r}")
        out[name] = float(v)
    check_params(out)
    return out


@dataclasses.dataclass
class TrialData:
    """One trial's record: conditions and sampled signals (``delta`` where measured)."""

    spec: TrialSpec
    f_t: np.ndarray
    f_v: np.ndarray
    f_w: np.ndarray
    f_v_dot: np.ndarray
    delta: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.f_t)
        for name in ("f_v", "f_w", "f_v_dot", "delta"):
            x = getattr(self, name)
            if x is not None and len(x) != n:
                raise ValueError(f"signal {name} has {len(x)} samples, f_t has {n}")

    @property
    def n_samples(self) -> int:
        return len(self.f_t)


@dataclasses.dataclass
class Experiment:
    """An experiment: sample time and trials by name (Table 2 names for the built-in)."""

    Ts: float
    trials: dict[str, TrialData]

    def time(self, name: str) -> np.ndarray:
        return np.arange(self.trials[name].n_samples) * self.Ts

    def decimated(self, Ts: float) -> Experiment:
        """The experiment at a sample time ``Ts``, an integer multiple of its own: every
        ``Ts / self.Ts``-th sample (inputs are held over a sample, MODEL.md §8)."""
        step = Ts / self.Ts
        if step < 1 - 1e-9 or abs(step - round(step)) > 1e-9:
            raise ValueError(f"Ts {Ts:g} is not an integer multiple of the experiment's "
                             f"Ts {self.Ts:g}")
        m = round(step)
        if m == 1:
            return self
        pick = lambda x: None if x is None else x[::m]
        trials = {name: TrialData(t.spec, pick(t.f_t), pick(t.f_v), pick(t.f_w),
                                  pick(t.f_v_dot), pick(t.delta))
                  for name, t in self.trials.items()}
        return Experiment(self.Ts * m, trials)


# Five synthetic drivers around Table 5, for tests, benchmarks and the demo. As the
# paper found between its five drivers (§5.3, Fig. 8), they differ mostly in the cost
# weighting q_delta and the process noise W; the sensory and neuromuscular parameters
# move a little. Driver 1 is Table 5 itself.
SYNTHETIC_DRIVERS: tuple[dict, ...] = (
    TABLE5,
    {**TABLE5, "q_delta": {"fast": 0.25, "slow": 0.15}, "W": 0.22, "V_a": 0.40,
     "tau_vi": 0.15},
    {**TABLE5, "q_delta": {"fast": 0.07, "slow": 0.05}, "W": 0.45, "w_nm": 11.0,
     "z_nm": 0.50},
    {**TABLE5, "q_delta": {"fast": 0.18, "slow": 0.11}, "W": 0.28, "V_w": 0.040,
     "tau_ve": 0.21},
    {**TABLE5, "q_delta": {"fast": 0.10, "slow": 0.065}, "W": 0.38, "V_p": 1.3,
     "T_p": 0.75, "T_t": {"fast": 0.0, "slow": -0.45}},
)
