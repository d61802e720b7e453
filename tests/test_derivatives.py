"""Derivatives of the prediction on the production path (``predict_experiment``:
trials of a group one after the other by ``lax.map``, each member's own switch
branches): forward mode (``prediction_jacobian``) against finite differences and
against reverse mode, on a trial of each kind and vehicle, on and off the sample grid;
infeasible members in a population. One program serves them: a population Jacobian
(``jacobian_population``) whose primal outputs are also the finite differences'
predictions; a second, the gradient, checks reverse mode. Both are compiled for the
``LEAN`` estimator, which compiles in about half the time of ``FAST``; the same
derivative rules serve both (``FAST``'s derivatives: test_identify.py, against central
differences and against plain jvps of the Jacobian's columns, on a smaller
experiment whose programs that file compiles anyway)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TS, forcing

import jaxdriver as jd
from jaxdriver.experiment import PARAM_NAMES, TABLE5, TRIALS, Experiment, TrialData

# A trial of each kind for each vehicle: no target, target without preview, preview.
NAMES = ("A3", "A10", "A6", "A13", "A7", "A14")
N = 400
GRID = ("tau_vi", "tau_ve", "T_t", "T_p")  # delays: a kink at each sample (MODEL.md §9)
OFF_GRID = {"tau_vi": 0.1637, "tau_ve": 0.1862, "T_p": 0.8476}
STEP = 1e-5  # relative step of the finite differences


@functools.cache
def experiment():
    exp = Experiment(TS, {n: TrialData(TRIALS[n], **{k: forcing(n, N)[k] for k in
                                                     ("f_t", "f_v", "f_v_dot", "f_w")})
                          for n in NAMES})
    prepared = jd.prepare(exp, strategy=jd.LEAN)
    assert len(prepared.groups) == 3
    return prepared


def member(off_grid: bool):
    params = jd.simulate.params_by_vehicle(TABLE5, ("fast", "slow"))
    if off_grid:
        params = {v: p.replace(**OFF_GRID, T_t=-0.5531 if v == "slow" else -0.0331)
                  for v, p in params.items()}
    return params


def stack(members):
    return jax.tree.map(lambda *x: jnp.stack(x), *members)


def direction(params, off_grid: bool, seed: int):
    """A random direction in the columns' space, scaled to each parameter; on the grid
    the delays only move up, into the cell whose derivative the model gives."""
    columns = jd.parameter_columns(params)
    rng = np.random.default_rng(seed)
    v = rng.normal(size=len(columns))
    for j, (name, vehicle) in enumerate(columns):
        x = float(getattr(params[vehicle or "slow"], name))
        v[j] *= max(abs(x), 0.01)
        if not off_grid and name in GRID:
            v[j] = abs(v[j])
    return columns, v


def moved(params, columns, v, t):
    """``params`` moved by ``t v``."""
    out = dict(params)
    for (name, vehicle), vj in zip(columns, v):
        for u in out:
            if vehicle in (None, u):
                out[u] = out[u].replace(**{name: float(getattr(out[u], name)) + t * vj})
    return out


@functools.cache
def cases():
    """Both members' predictions and Jacobians beside two infeasible members
    (q_delta = NaN: a broken member; q_delta = 0: the LQR has no solution), and the
    finite-difference predictions along one random direction for each good member."""
    prepared = experiment()
    good = [member(False), member(True)]
    bad = [{v: p.replace(q_delta=np.nan) for v, p in good[0].items()},
           {v: p.replace(q_delta=0.0) for v, p in good[0].items()}]
    directions = [direction(g, off, seed=i) for i, (g, off) in
                  enumerate(zip(good, (False, True)))]
    steps = [(0.0, STEP, 2 * STEP), (STEP, -STEP)]  # one-sided on the grid, else central
    shifted = [moved(g, c, v, t) for g, (c, v), ts in zip(good, directions, steps)
               for t in ts]
    # Each delay a hair below and above its grid value, and a tenth of a sample up.
    grid = [{u: p.replace(**{name: float(getattr(p, name)) + d}) for u, p in good[0].items()}
            for name in GRID for d in (-1e-9, 1e-9, 0.1 * TS)]
    members = good + bad + shifted + grid
    preds, jacs = jd.jacobian_population(stack(members), prepared)
    fd_preds = jax.tree.map(lambda x: x[len(good + bad):], preds)
    return good, directions, preds, jacs, fd_preds, stack(members)


def test_continuous_across_grid_points():
    """The prediction is continuous in each delay at a grid point (MODEL.md §9), and a
    tenth of a sample moves it visibly (the parameter acts)."""
    _, _, preds, _, fd, _ = cases()
    for k, name in enumerate(GRID):
        for n in NAMES:
            at = np.asarray(preds[n].delta[0])
            below, above, moved_ = (np.asarray(fd[n].delta[5 + 3 * k + i]) for i in range(3))
            scale = np.abs(at).max()
            assert np.abs(above - below).max() < 1e-5 * scale, (name, n)
            assert np.abs(at - below).max() < 1e-5 * scale, (name, n)
            acts = np.abs(moved_ - at).max() > 1e-4 * scale
            # T_t and T_p act on trials with preview only (MODEL.md §5).
            assert acts == (name in ("tau_vi", "tau_ve") or TRIALS[n].uses_preview), (name, n)


@pytest.mark.parametrize("off_grid", [False, True], ids=["on_grid", "off_grid"])
def test_jacobian_matches_finite_differences(off_grid):
    good, directions, preds, jacs, fd, _ = cases()
    i = int(off_grid)
    columns, v = directions[i]
    assert columns == jd.parameter_columns(good[i])
    assert len(columns) == len(PARAM_NAMES) + 2  # q_delta and T_t per vehicle
    for name in NAMES:
        delta = lambda m, name=name: np.asarray(fd[name].delta[m])
        if off_grid:
            slope = (delta(3) - delta(4)) / (2 * STEP)
        else:
            slope = (-3 * delta(0) + 4 * delta(1) - delta(2)) / (2 * STEP)
        assert bool(preds[name].ok[i])
        Jv = np.asarray(jacs[name][i]) @ v
        assert np.abs(slope).max() > 0
        err = np.abs(Jv - slope).max() / np.abs(slope).max()
        assert err < 1e-6, (name, err)


@functools.cache
def gradient():
    """Weights ``w`` per trial and the compiled gradient of ``sum w' delta_sim``."""
    prepared = experiment()
    rng = np.random.default_rng(7)
    w = {n: jnp.asarray(rng.normal(size=N)) for n in NAMES}
    loss = lambda q: sum(jnp.sum(w[n] * pred.delta)
                         for n, pred in jd.predict_experiment(q, prepared).items())
    return w, jax.jit(jax.grad(loss))


@pytest.mark.parametrize("off_grid", [False, True], ids=["on_grid", "off_grid"])
def test_forward_mode_equals_reverse_mode(off_grid):
    """``w' (J v) = (J' w)' v``, the gradient by reverse mode (the transposed tangent
    solves) against the Jacobian by forward mode."""
    good, directions, _, jacs, _, _ = cases()
    i = int(off_grid)
    columns, v = directions[i]
    w, grad_fn = gradient()
    grad = grad_fn(good[i])
    g = np.array([sum(float(getattr(grad[u], name)) for u in grad if vehicle in (None, u))
                  for name, vehicle in columns])
    forward = sum(float(np.asarray(w[n]) @ (np.asarray(jacs[n][i]) @ v)) for n in NAMES)
    reverse = float(g @ v)
    assert abs(forward - reverse) <= 1e-10 * abs(reverse), (forward, reverse)


def test_infeasible_members_are_flagged_and_have_finite_zero_jacobians():
    _, _, preds, jacs, _, _ = cases()
    for n in NAMES:
        assert list(np.asarray(preds[n].ok[:4])) == [True, True, False, False]
        J = np.asarray(jacs[n])
        assert np.all(np.isfinite(J)) and np.all(np.isfinite(np.asarray(preds[n].delta)))
        assert np.all(J[2:4] == 0.0)
        assert np.abs(J[0]).max() > 0


def test_parameter_columns():
    cols = jd.parameter_columns(("slow", "fast"), ("q_delta", "W", "T_t"))
    assert cols == (("q_delta", "fast"), ("q_delta", "slow"), ("W", None), ("T_t", "fast"),
                    ("T_t", "slow"))
    with pytest.raises(ValueError, match="unknown parameter"):
        jd.parameter_columns(("fast",), ("q_delta", "tau"))


def test_population_jacobian_compiles_once():
    """A second call with the same shapes reuses the compiled program."""
    *_, members = cases()
    compiled = jd.jacobian_population._cache_size()
    jd.jacobian_population(jax.tree.map(lambda x: x * 1.01, members), experiment())
    assert jd.jacobian_population._cache_size() == compiled
