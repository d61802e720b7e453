"""Plant assembly (MODEL.md §§2-7, §9): the world the driver steers and the driver's
internal model, as pure functions of the parameters with fixed array shapes.

State ordering of the continuous plant (26 states):

    0 v, 1 w, 2 y, 3 psi, 4 delta, 5 delta', 6-7 canals, 8-9 otoliths,   (world, 10)
    10-15 lateral filter x_fv, 16-21 yaw filter x_fw, 22-25 target filter x_ft.

The driver's internal model is written at the *base time* ``b = k - D``, ``D = min of
the integer parts of the two delays`` (filter-then-predict): the optimal estimate of
the present is the Kalman estimate at ``k - D`` propagated ``D`` steps with the known
commands, because the process noise after ``k - D`` is independent of every
measurement so far. Only the relative delay between the visual and vestibular
channels then needs delay-line states. Its state is

    [26 plant | 4 lag-1 copies of (y, psi, a_ve, w_ve) | 2 x n_long longer lags of the
     more-delayed channel pair | n_reg target register]

Register entry ``j`` of the state at time ``t`` holds ``ft~(t - a - 1 + j)``, ``a =
i_v - D`` the visual channel's lag behind base time; its newest entry is fed by the
target filter. Unmeasured register entries
and unused lag slots leave the steering unchanged (MODEL.md §7), which is what keeps
the shapes fixed across a population.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxdriver.experiment import (
    NO_PREVIEW_T_P,
    PHYSICAL_RANGE,
    SEARCH_BOUNDS,
    T_REF,
    TABLE5,
    DriverParams,
    TrialSpec,
    params_for_vehicle,
)
from jaxdriver.forcing import LATERAL_FILTER, TARGET_FILTER, yaw_filter, zoh

# Vestibular dynamics (eqs. 6-7).
SCC_GAIN, SCC_T1, SCC_T2 = 458.4, 80.0, 5.73
OTO_GAIN, OTO_TZ, OTO_T1, OTO_T2 = 0.4, 10.0, 5.0, 0.016

# Continuous-state indices.
V, W, Y, PSI, DELTA, DDELTA = range(6)
SCC = slice(6, 8)
OTO = slice(8, 10)
N_WORLD = 10
FV = slice(10, 16)
FW = slice(16, 22)
FT = slice(22, 26)
N_PLANT = 26
# Sensed signals, in the order of the lag-1 block.
SIG_Y, SIG_PSI, SIG_A, SIG_W = range(4)
# The LQR's split of the state (lqg.py): the states the command moves (vehicle and
# neuromuscular), and the exogenous states that move them or the cost but evolve on
# their own (forcing filters; the target register, register_states). The canals,
# otoliths and lag lines affect neither the vehicle nor the cost: their gains are zero.
CONTROLLED_STATES = np.r_[0:6]
FILTER_STATES = np.r_[10:26]

_FRAC_EPS = 1e-9  # tolerance for reading T/Ts as an integer when sizing arrays
_SNAP = 1e-9  # samples: a delay this close to an integer is on the grid


def split_delay(d):
    """``d = i + f`` samples, ``0 <= f < 1`` (MODEL.md §9).

    A value within rounding of an integer counts as that integer (``f = 0``): ``0.55 /
    0.01`` is not exactly 55 in floating point, and a grid value should sit at the
    start of its cell whatever the rounding. The model is continuous, so the choice
    changes nothing but which one-sided derivative the gradient is at a grid point.
    """
    i = jnp.floor(d + _SNAP)
    return i.astype(jnp.int32), d - i


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Static array sizes of one trial kind: sized from parameter bounds, never values.

    n_long: slots of the longer relative-delay lag line (lags 2 .. n_long + 1).
    n_prev: preview-point slots (full points plus the fractional one).
    n_reg: target-register length (0 for a trial without target).
    d_max: largest base delay D.
    """

    n_long: int
    n_prev: int
    n_reg: int
    d_max: int

    @property
    def n_state(self) -> int:
        return N_PLANT + 4 + 2 * self.n_long + self.n_reg

    @property
    def n_meas(self) -> int:
        return self.n_prev + 2

    @classmethod
    def for_trial(cls, spec: TrialSpec, Ts: float, bounds: dict | None = None) -> Sizes:
        """Sizes that hold every parameter set inside ``bounds`` for this trial."""
        b = dict(SEARCH_BOUNDS if bounds is None else bounds)

        def steps(x):
            return math.floor(x / Ts + _FRAC_EPS)

        lo = min(b["tau_vi"][0], b["tau_ve"][0])
        hi = max(b["tau_vi"][1], b["tau_ve"][1])
        i_lo, i_hi = steps(lo), steps(hi) + 1  # +1: rounding of d/Ts in float
        n_long = max(i_hi - i_lo, 0)
        d_max = steps(min(b["tau_vi"][1], b["tau_ve"][1])) + 1
        t_p = b["T_p"][1] if spec.uses_preview else NO_PREVIEW_T_P
        n_prev = steps(t_p) + 3  # full points 0..N_p, the fractional point, rounding slack
        # The register holds every measured point and ft~(k) for the LQR (entry a + 1).
        n_reg = max(n_prev + 1, n_long + 2) if spec.has_target else 0
        return cls(n_long=n_long, n_prev=n_prev, n_reg=n_reg, d_max=d_max)

    def cover(self, other: Sizes) -> Sizes:
        return Sizes(*(max(a, b) for a, b in zip(dataclasses.astuple(self),
                                                  dataclasses.astuple(other))))


class Conditions(NamedTuple):
    """A trial's numbers as arrays (vehicle of Table 1, amplitudes of Table 2), so that
    trials of one kind can be stacked and mapped over."""

    m: jnp.ndarray
    l_f: jnp.ndarray
    l_r: jnp.ndarray
    C_f: jnp.ndarray
    C_r: jnp.ndarray
    I: jnp.ndarray
    G: jnp.ndarray
    U: jnp.ndarray
    W_t: jnp.ndarray
    W_v: jnp.ndarray
    W_w: jnp.ndarray

    @classmethod
    def of(cls, spec: TrialSpec) -> Conditions:
        v = dataclasses.asdict(spec.vehicle)
        v.update(W_t=spec.W_t, W_v=spec.W_v, W_w=spec.W_w)
        return cls(**{k: jnp.asarray(float(x)) for k, x in v.items()})


@dataclasses.dataclass(frozen=True)
class Strategy:
    """How the estimator's cost is cut to each member's own structure: exact whatever the
    setting (the results agree to rounding), a trade of run time against compile time.
    Each choice is a ``lax.switch`` whose branches a member takes one of (one compiled
    estimator per branch).

    core_registers: register lengths the core Kalman DARE is solved at on a trial with
      target (``lqg.register_buckets``); a member takes the shortest that holds its
      preview points.
    response_registers: register lengths the rest of the estimator (gains, Markov
      sequences) runs at on the short lag line.
    lag_lines: lag-line lengths (samples of relative sensory delay) shorter than the
      whole one that the estimator runs at where the member's relative delay fits.
    """

    core_registers: int = 8
    response_registers: int = 4
    lag_lines: tuple[int, ...] = (8,)

    def __post_init__(self):
        if self.core_registers < 1 or self.response_registers < 1:
            raise ValueError("Strategy: core_registers and response_registers must be >= 1")
        if any(n < 1 for n in self.lag_lines):
            raise ValueError("Strategy: lag_lines must be positive lengths")


FAST = Strategy()  # the fastest run: every cut
LEAN = Strategy(core_registers=1, response_registers=1, lag_lines=())  # the shortest compile


@dataclasses.dataclass(frozen=True)
class TrialKind:
    """The static structure of a trial: array sizes, whether T_p, T_t apply, and the
    estimator's strategy."""

    sizes: Sizes
    uses_preview: bool
    has_target: bool
    strategy: Strategy = FAST

    @classmethod
    def of(cls, spec: TrialSpec, Ts: float, bounds: dict | None = None,
           strategy: Strategy = FAST) -> TrialKind:
        return cls(Sizes.for_trial(spec, Ts, bounds), spec.uses_preview, spec.has_target,
                   strategy)


class World(NamedTuple):
    """Discrete world: vehicle, neuromuscular, canals, otoliths (MODEL.md §8).

    Inputs ``[u, f_v, f_v', f_w]`` held over a sample; outputs ``[y, psi, a_ve, w_ve,
    delta]`` as ``C x + D f``.
    """

    A: jnp.ndarray  # (10, 10)
    B: jnp.ndarray  # (10, 4)
    C: jnp.ndarray  # (5, 10)
    D: jnp.ndarray  # (5, 4)


def _world_continuous(veh, w_nm, z_nm):
    """Continuous world: ``x' = A x + B [u, f_v, f_v', f_w]``, outputs ``C x + D f``."""
    m, a, b, Cf, Cr, Iz, G, U = (veh.m, veh.l_f, veh.l_r, veh.C_f, veh.C_r, veh.I, veh.G,
                                 veh.U)
    a11 = -(Cf + Cr) / (m * U)
    a12 = (b * Cr - a * Cf) / (m * U) - U
    a21 = (b * Cr - a * Cf) / (Iz * U)
    a22 = -(a**2 * Cf + b**2 * Cr) / (Iz * U)
    b1 = Cf / (m * G)
    b2 = a * Cf / (Iz * G)
    # Canals: H = g s^2 / (s^2 + c1 s + c0) = g (1 - (c1 s + c0)/(s^2 + c1 s + c0)).
    g_s = SCC_GAIN / (SCC_T1 * SCC_T2)
    c1 = (SCC_T1 + SCC_T2) / (SCC_T1 * SCC_T2)
    c0 = 1.0 / (SCC_T1 * SCC_T2)
    # Otoliths: H = (n1 s + n0) / (s^2 + o1 s + o0).
    o1 = (OTO_T1 + OTO_T2) / (OTO_T1 * OTO_T2)
    o0 = 1.0 / (OTO_T1 * OTO_T2)
    n1 = OTO_GAIN * OTO_TZ / (OTO_T1 * OTO_T2)
    n0 = OTO_GAIN / (OTO_T1 * OTO_T2)

    A = jnp.zeros((N_WORLD, N_WORLD))
    B = jnp.zeros((N_WORLD, 4))
    A = A.at[V, V].set(a11).at[V, W].set(a12).at[V, DELTA].set(b1)
    A = A.at[W, V].set(a21).at[W, W].set(a22).at[W, DELTA].set(b2)
    A = A.at[Y, V].set(1.0).at[Y, PSI].set(U)
    B = B.at[Y, 1].set(1.0)  # + f_v
    A = A.at[PSI, W].set(1.0)
    B = B.at[PSI, 3].set(1.0)  # + f_w
    A = A.at[DELTA, DDELTA].set(1.0)
    A = A.at[DDELTA, DELTA].set(-(w_nm**2)).at[DDELTA, DDELTA].set(-2 * z_nm * w_nm)
    B = B.at[DDELTA, 0].set(w_nm**2)
    # Canals driven by the total yaw rate r = w + f_w.
    A = A.at[6, 7].set(1.0).at[7, 6].set(-c0).at[7, 7].set(-c1).at[7, W].set(1.0)
    B = B.at[7, 3].set(1.0)
    # Otoliths driven by a_y = v' + f_v' + U (w + f_w).
    A = A.at[8, 9].set(1.0).at[9, 8].set(-o0).at[9, 9].set(-o1)
    A = A.at[9, V].add(a11).at[9, W].add(a12 + U).at[9, DELTA].add(b1)
    B = B.at[9, 2].set(1.0).at[9, 3].set(U)

    C = jnp.zeros((5, N_WORLD))
    D = jnp.zeros((5, 4))
    C = C.at[0, Y].set(1.0).at[1, PSI].set(1.0)
    C = C.at[2, 8].set(n0).at[2, 9].set(n1)
    C = C.at[3, 6].set(-g_s * c0).at[3, 7].set(-g_s * c1).at[3, W].set(g_s)
    D = D.at[3, 3].set(g_s)  # canal feedthrough of f_w
    C = C.at[4, DELTA].set(1.0)
    return A, B, C, D


def world_model(veh, w_nm, z_nm, Ts: float) -> World:
    A, B, C, D = _world_continuous(veh, w_nm, z_nm)
    Ad, Bd = zoh(A, B, Ts)
    return World(Ad, Bd, C, D)


def internal_plant(veh, w_nm, z_nm, Ts: float):
    """The driver's internal plant (§7): world plus the three forcing filters, ZOH at
    Ts with inputs ``[u, w_v, w_w, w_t]``. Returns ``(Ad, Bd, C_out)``, C_out the rows
    of ``[y, psi, a_ve, w_ve]`` over the 26 states."""
    Aw, Bw, Cw, Dw = _world_continuous(veh, w_nm, z_nm)
    fv, fw, ft = LATERAL_FILTER, yaw_filter(veh.U), TARGET_FILTER
    # World inputs f_v, f_v', f_w become filter outputs.
    F = jnp.zeros((3, N_PLANT - N_WORLD))
    F = F.at[0, 0:6].set(fv.C).at[1, 0:6].set(fv.C @ fv.A).at[2, 6:12].set(fw.C)
    A = jnp.zeros((N_PLANT, N_PLANT))
    A = A.at[:N_WORLD, :N_WORLD].set(Aw).at[:N_WORLD, N_WORLD:].set(Bw[:, 1:] @ F)
    A = A.at[FV, FV].set(fv.A).at[FW, FW].set(fw.A).at[FT, FT].set(ft.A)
    B = jnp.zeros((N_PLANT, 4))
    B = B.at[:N_WORLD, 0].set(Bw[:, 0])
    B = B.at[FV, 1].set(fv.B).at[FW, 2].set(fw.B).at[FT, 3].set(ft.B)
    C = jnp.zeros((4, N_PLANT))
    C = C.at[:, :N_WORLD].set(Cw[:4]).at[:, N_WORLD:].set(Dw[:4, 1:] @ F)
    Ad, Bd = zoh(A, B, Ts)
    return Ad, Bd, C


class DriverModel(NamedTuple):
    """The driver's internal model at base time, and what the simulation needs."""

    Phi: jnp.ndarray  # (n, n)
    Gam: jnp.ndarray  # (n, 4) ZOH columns of [u, w_v, w_w, w_t]
    Qn: jnp.ndarray  # (4, 4) per-sample process-noise covariance
    H: jnp.ndarray  # (m, n) measurement rows
    precision: jnp.ndarray  # (m,) inverse measurement variances (0: no measurement)
    e0: jnp.ndarray  # (n,) LQR tracking error row e_0 = ft~(k) - y(k), real-time layout
    D: jnp.ndarray  # int: base delay
    i_v: jnp.ndarray  # int, integer visual delay
    f_v: jnp.ndarray  # fractional visual delay
    i_e: jnp.ndarray
    f_e: jnp.ndarray
    dist: jnp.ndarray  # (m - 2,) distance ahead of each visual row's preview point, n U Ts
    # The same rows with both channels at lag 0 (only core states, ``core_states``), the
    # integer lag of the more-delayed channel behind the other, and whether the visual
    # channel is the less delayed one: the Kalman filter by channels (lqg.py) uses them.
    H_aligned: jnp.ndarray  # (m, n)
    rel_lag: jnp.ndarray  # int
    visual_first: jnp.ndarray  # bool
    n_p: jnp.ndarray  # int: index of the last full preview point (the next is fractional)
    # What the visual rows share (``h_times``): the sensed y and psi, (2, n), in H and
    # in H_aligned; visual row n is -(y + dist[n] psi) plus two register entries.
    sight: jnp.ndarray
    sight_aligned: jnp.ndarray


def admissible(p: DriverParams, kind: TrialKind, Ts: float):
    """Whether ``p`` is finite, inside its physical range, and fits the trial kind's
    array sizes (delays, relative delay and preview within the bounds they were sized
    for). Outside, the model is undefined or the fixed shapes cannot hold it."""
    ok = jnp.asarray(True)
    for name in PHYSICAL_RANGE:
        ok = ok & in_range(name, getattr(p, name))
    sizes = kind.sizes
    i_v, _ = split_delay(p.tau_vi / Ts)
    i_e, _ = split_delay(p.tau_ve / Ts)
    ok = ok & (jnp.minimum(i_v, i_e) <= sizes.d_max) & (jnp.abs(i_v - i_e) <= sizes.n_long)
    if kind.uses_preview:
        n_p, _ = split_delay(p.T_p / Ts)
        ok = ok & (n_p <= sizes.n_prev - 2)
    return ok


def in_range(name: str, x):
    """Whether a parameter value is finite and inside its physical range."""
    lo, hi = PHYSICAL_RANGE[name]
    return jnp.isfinite(x) & (x >= lo) & (x <= hi)


# A feasible stand-in for inadmissible members: computing with it keeps every value
# and gradient of a batch finite; the member itself is flagged.
_STAND_IN = params_for_vehicle(TABLE5, "fast")


def guard_neuromuscular(w_nm, z_nm):
    """``(w_nm, z_nm)``, or the stand-in's where either is outside its physical range:
    for what depends on the world alone (``closedloop.command_response``)."""
    ok = in_range("w_nm", w_nm) & in_range("z_nm", z_nm)
    return jnp.where(ok, w_nm, _STAND_IN["w_nm"]), jnp.where(ok, z_nm, _STAND_IN["z_nm"])


def guard(p: DriverParams, kind: TrialKind, Ts: float) -> tuple[DriverParams, jnp.ndarray]:
    """``(p, True)`` for an admissible ``p``, else ``(stand-in, False)``."""
    ok = admissible(p, kind, Ts)
    safe = DriverParams(*(jnp.where(ok, x, _STAND_IN[name]) for name, x in zip(p._fields, p)))
    return safe, ok


def effective_preview(uses_preview: bool, p: DriverParams):
    """``(T_p, T_t)`` a trial uses: the identified ones only with preview and a target
    (MODEL.md §5)."""
    if uses_preview:
        return p.T_p, p.T_t
    return jnp.asarray(NO_PREVIEW_T_P), jnp.asarray(0.0)


def driver_model(p: DriverParams, cond: Conditions, kind: TrialKind, Ts: float
                 ) -> DriverModel:
    """The driver's internal model (§7, §9) of one trial at base time."""
    sizes = kind.sizes
    veh = cond
    Ad, Bd, Cout = internal_plant(veh, p.w_nm, p.z_nm, Ts)
    T_p, _ = effective_preview(kind.uses_preview, p)
    i_v, f_v = split_delay(p.tau_vi / Ts)
    i_e, f_e = split_delay(p.tau_ve / Ts)
    D = jnp.minimum(i_v, i_e)
    a, c = i_v - D, i_e - D  # relative lags of the two channels at base time
    vis_long = a > 0  # which pair rides the longer lag line

    nl, nr = sizes.n_long, sizes.n_reg
    n = sizes.n_state
    LAG1 = N_PLANT
    LONG = LAG1 + 4  # two blocks of nl: pair member 0, pair member 1
    REG = LONG + 2 * nl

    def unit(i):
        return jnp.zeros(n).at[i].set(1.0)

    out_rows = jnp.zeros((4, n)).at[:, :N_PLANT].set(Cout)

    def lag_row(sig: int, lag):
        """Row giving sensed signal ``sig`` at ``lag`` base steps ago."""
        is_long_pair = vis_long if sig in (SIG_Y, SIG_PSI) else ~vis_long
        slot = LONG + (sig % 2) * nl + jnp.clip(lag - 2, 0, max(nl - 1, 0))
        long_row = unit(slot) * is_long_pair if nl > 0 else jnp.zeros(n)
        return jnp.where(lag == 0, out_rows[sig], jnp.where(lag == 1, unit(LAG1 + sig), long_row))

    Phi = jnp.zeros((n, n)).at[:N_PLANT, :N_PLANT].set(Ad)
    Phi = Phi.at[LAG1 : LAG1 + 4].set(out_rows)
    if nl > 0:
        for member in range(2):
            vis_sig, vest_sig = (SIG_Y, SIG_A) if member == 0 else (SIG_PSI, SIG_W)
            first = LONG + member * nl
            Phi = Phi.at[first, LAG1 + vis_sig].set(vis_long.astype(float))
            Phi = Phi.at[first, LAG1 + vest_sig].set((~vis_long).astype(float))
            idx = np.arange(1, nl)
            Phi = Phi.at[first + idx, first + idx - 1].set(1.0)
    if nr > 0:
        idx = np.arange(nr - 1)
        Phi = Phi.at[REG + idx, REG + idx + 1].set(1.0)
        Phi = Phi.at[REG + nr - 1, FT].set(TARGET_FILTER.C)
    Gam = jnp.zeros((n, 4)).at[:N_PLANT].set(Bd)

    # Visual rows: z_n = (1 - f_v) e_n(k - i_v) + f_v e_n(k - i_v - 1),
    # e_n(j) = ft~(j + n) - y(j) - n U Ts psi(j).
    npts = np.arange(sizes.n_prev, dtype=float)
    dist = veh.U * Ts * npts[:, None]

    def sight(a):
        """The sensed y and psi, the visual channel ``a`` base steps behind."""
        return jnp.stack([(1 - f_v) * lag_row(sig, a) + f_v * lag_row(sig, a + 1)
                          for sig in (SIG_Y, SIG_PSI)])

    def rows(a, c):
        """Measurement rows with the visual channel ``a`` and the vestibular ``c`` base
        steps behind (the register part is the same for every ``a``: the register is
        laid out relative to the visual channel's time)."""
        y, psi = sight(a)
        vis = -y[None, :] - dist * psi[None, :]
        if nr > 0:
            j = np.arange(sizes.n_prev)
            vis = vis.at[j, REG + j + 1].add(1 - f_v).at[j, REG + j].add(f_v)
        vest = jnp.stack([
            (1 - f_e) * lag_row(sig, c) + f_e * lag_row(sig, c + 1) for sig in (SIG_A, SIG_W)
        ])
        return jnp.concatenate([vis, vest])

    H = rows(a, c)
    H_aligned = rows(0, 0)

    # Precisions (§9): full points up to N_p, the point N_p + 1 scaled by the fraction.
    scale = Ts / T_REF
    n_p, f_p = split_delay(T_p / Ts)
    weight = jnp.where(npts <= n_p, 1.0, jnp.where(npts == n_p + 1, f_p, 0.0))
    precision = jnp.concatenate([
        weight * scale / p.V_p**2,
        jnp.stack([scale / p.V_a**2, scale / p.V_w**2]),
    ])
    Qn = jnp.diag(jnp.stack([p.W**2, cond.W_v**2, cond.W_w**2, cond.W_t**2])) / scale

    e0 = -unit(Y)
    if nr > 0:
        e0 = e0 + unit(REG + a + 1)  # entry j holds ft~(t - a - 1 + j) at the state's time t
    return DriverModel(Phi, Gam, Qn, H, precision, e0, D, i_v, f_v, i_e, f_e, dist[:, 0],
                       H_aligned, jnp.abs(a - c), ~vis_long, n_p, sight(a), sight(0))


def h_times(model: DriverModel, sizes: Sizes, X, aligned: bool = False):
    """``H @ X`` (``H_aligned @ X`` if ``aligned``) by structure: the visual rows are
    ``-(y + dist psi)``, the same two rows for every preview point, plus two register
    entries each; the two vestibular rows are taken as they are. ``O(n k)`` instead of
    ``O(m n k)``."""
    H, s = (model.H_aligned, model.sight_aligned) if aligned else (model.H, model.sight)
    y, psi = s @ X
    vis = -y[None] - model.dist[:, None] * psi[None]
    if sizes.n_reg > 0:
        reg = sizes.n_state - sizes.n_reg
        j = np.arange(sizes.n_prev)
        vis = vis + (1 - model.f_v) * X[reg + j + 1] + model.f_v * X[reg + j]
    return jnp.concatenate([vis, H[sizes.n_prev:] @ X])


def _shift_sources(sizes: Sizes) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``Phi``, the (at most two) columns outside the plant where it can
    be non-zero, ``-1`` for none: the shifts of the lag line and the register
    (``driver_model``). Everything else in ``Phi`` is in the plant's 26 columns."""
    n, nl = sizes.n_state, sizes.n_long
    long, reg = N_PLANT + 4, n - sizes.n_reg
    src = -np.ones((2, n), int)
    for member, (vis_sig, vest_sig) in enumerate(((SIG_Y, SIG_A), (SIG_PSI, SIG_W))):
        first = long + member * nl
        if nl > 0:
            src[:, first] = N_PLANT + vis_sig, N_PLANT + vest_sig
            src[0, first + 1 : first + nl] = np.arange(first, first + nl - 1)
    src[0, reg : n - 1] = np.arange(reg + 1, n)
    return src[0], src[1]


def phi_times(Phi, sizes: Sizes, X):
    """``Phi @ X`` by structure: a product over the plant's columns and gathers for the
    shifts, ``O(26 n k)`` instead of ``O(n^2 k)``."""
    Y = Phi[:, :N_PLANT] @ X[:N_PLANT]
    rows = np.arange(sizes.n_state)
    for src in _shift_sources(sizes):
        has = src >= 0
        if has.any():
            col = np.where(has, src, 0)
            Y = Y + jnp.where(has, Phi[rows, col], 0.0)[:, None] * X[col]
    return Y


def core_states(sizes: Sizes) -> np.ndarray:
    """Indices of the state without the longer lag line: plant, lag-1 copies, register.
    Under ``Phi`` they evolve on their own (the lag line only receives from them)."""
    return np.r_[0 : N_PLANT + 4, register_states(sizes)]


def target_states(sizes: Sizes) -> np.ndarray:
    """Indices of the target subsystem, target filter and register: independent of the
    rest under ``Phi`` and the process noise (its own noise ``w_t``), coupled to it only
    by the visual measurements."""
    return np.r_[FT, register_states(sizes)]


def register_states(sizes: Sizes) -> np.ndarray:
    """Indices of the target register: entry ``j`` shifts to ``j - 1`` each step and the
    last is fed by the target filter (``driver_model``)."""
    return np.arange(sizes.n_state - sizes.n_reg, sizes.n_state)  # the last block
