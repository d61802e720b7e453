"""Identification (identify.py): the objective of eq. 13 against scipy, its Jacobian
against central differences, refinement and CMA-ES on noise-free data, resume, and
failed members.

One small experiment serves every test: the two f_v-only trials (A3 fast, A10 slow; one
trial kind, so one compiled program), 20 s at Ts = 0.05 s, cost window 5-20 s."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jaxdriver import identify
from jaxdriver.experiment import PARAM_NAMES, TABLE5, TRIALS
from jaxdriver.plant import FAST
from jaxdriver.population import predict_population
from jaxdriver.simulate import (
    generate_experiment,
    parameter_columns,
    params_by_vehicle,
    predict_experiment,
)

WINDOW = (5.0, 20.0)
FREE = ("q_delta", "w_nm", "tau_vi")  # four columns: q_delta per vehicle


@pytest.fixture(scope="module")
def setup():
    exp = generate_experiment(TABLE5, trials=["A3", "A10"], duration=20.0, Ts=0.05,
                              noise=False)
    # A stable, non-trivial noise model for each trial: the weighting is D/C times the
    # low-pass.
    models = {"A3": _Poly([1.0, -0.6], [1.0, 0.3]), "A10": _Poly([1.0, -1.2, 0.5], [1.0, -0.2])}
    # FAST, the identification's default (test_derivatives.py checks LEAN).
    obj = identify.make_objective(exp, models, window=WINDOW, strategy=FAST)
    base = params_by_vehicle(TABLE5, obj.prepared.vehicles)
    space = identify.SearchSpace.of(FREE, obj.prepared.vehicles)
    return exp, models, obj, base, space


class _Poly:
    def __init__(self, C, D):
        self.C, self.D = np.array(C), np.array(D)


def _eq13(exp, models, name, delta_sim):
    """Eq. 13 by scipy: D/C, then the ZOH-discretised low-pass, from zero state."""
    b, a = scipy.signal.cont2discrete(([900.0], [1.0, 60.0, 900.0]), exp.Ts, method="zoh")[:2]
    m = models[name]
    e = scipy.signal.lfilter(np.ravel(b), np.ravel(a),
                             scipy.signal.lfilter(m.D, m.C, delta_sim - exp.trials[name].delta))
    t = exp.time(name)
    return e[(t >= WINDOW[0]) & (t < WINDOW[1])]


def test_objective_equals_scipy(setup):
    exp, models, obj, _, _ = setup
    rng = np.random.default_rng(0)
    deltas = {n: exp.trials[n].delta + 0.01 * rng.standard_normal(exp.trials[n].n_samples)
              for n in obj.names}
    eps = obj.errors({n: jnp.asarray(d) for n, d in deltas.items()})
    for n in obj.names:
        ref = _eq13(exp, models, n, deltas[n])
        np.testing.assert_allclose(eps[n], ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_cost_residuals_and_jacobian(setup):
    """Cost = r'r on the production paths; at the truth 0 (noise-free data); the
    Jacobian of the residuals matches central differences of the cost."""
    _, _, obj, base, space = setup
    u_true = space.coordinates(space.read(base))
    u = np.clip(u_true + np.array([0.05, -0.04, 0.03, -0.02]), 0, 1)
    h = 1e-5
    U = np.concatenate([[u_true, u], u + h * np.eye(4), u - h * np.eye(4)])
    costs, ok = identify.population_cost(space.params(U, base), obj)
    assert np.all(ok)
    r, J, ok_r, _ = identify.population_residuals(space.params(U[:2], base), obj)
    assert np.all(ok_r)
    # At the truth both are rounding noise (~1e-30): the bound is relative to a cost's scale.
    np.testing.assert_allclose(costs[:2], jnp.sum(r**2, axis=1), rtol=1e-12,
                               atol=1e-12 * costs[1])
    assert costs[0] < 1e-20 * costs[1]
    fd = (costs[2:6] - costs[6:10]) / (2 * h)
    J_u = np.asarray(J[1])[:, space.jacobian_columns(base)] * space.scale(u)
    np.testing.assert_allclose(2 * J_u.T @ r[1], fd, rtol=1e-6)


def test_trial_weights(setup):
    """``for_trials`` moves the whole cost onto some trials: the cost of A3 alone is
    its mean(eps^2), and the residuals of the other trial are zero rows."""
    exp, models, obj, base, space = setup
    u = np.clip(space.coordinates(space.read(base)) + 0.05, 0, 1)
    params = space.params(np.stack([u, u]), base)
    one = obj.for_trials(["A3"])
    cost, _ = identify.population_cost(params, one)
    r, _, _, deltas = identify.population_residuals(params, one)
    ref = np.mean(_eq13(exp, models, "A3", np.asarray(deltas["A3"][0])) ** 2)
    np.testing.assert_allclose(cost[0], ref, rtol=1e-10)
    n3 = obj.windows["A3"][1] - obj.windows["A3"][0]
    assert np.all(r[0, n3:] == 0) and np.all(r[0, :n3] != 0)
    # A10 no longer counts and skips its estimator and closed loop (zeros); A3's
    # prediction is unchanged.
    assert np.all(np.asarray(deltas["A10"]) == 0)
    _, _, _, every = identify.population_residuals(params, obj)
    np.testing.assert_allclose(deltas["A3"], every["A3"], rtol=0, atol=1e-15)
    assert np.abs(np.asarray(every["A10"] - deltas["A10"])).max() > 0
    with pytest.raises(ValueError, match="not trials of the objective"):
        obj.for_trials(["A7"])


# Every parameter that acts on these trials (T_t and T_p act with preview only), but W:
# scaling all four noise amplitudes together leaves the Kalman gain and so delta_sim
# unchanged, which is why the procedure sets W from the noise ratio (§4.2).
ACTING = ("q_delta", "V_a", "V_w", "V_p", "tau_vi", "tau_ve", "w_nm", "z_nm")


def test_refinement_recovers_the_parameters(setup):
    """From a start 20 % off in every acting parameter, refinement recovers each to
    1e-3 relative (delays to 1e-3 s), lowers the cost, and leaves the others exact."""
    _, _, obj, base, _ = setup
    space = identify.SearchSpace.of(ACTING, obj.prepared.vehicles)
    x_true = space.read(base)
    start = x_true * (1 + 0.2 * np.resize([1, -1], space.size))
    c0 = float(identify.population_cost(space.params(np.stack([space.coordinates(start)] * 2),
                                                     base), obj)[0][0])
    res = identify.refine(obj, space, base, start)
    assert res.cost < 1e-12 * c0
    for (name, _), x, xt in zip(space.columns, res.x, x_true):
        tol = 1e-3 if name.startswith("tau") else 1e-3 * xt
        assert abs(x - xt) < tol, (name, x, xt)
    fitted = space.params(res.u, base)
    for v in base:
        for name in ("W", "T_t", "T_p"):
            assert float(getattr(fitted[v], name)) == float(getattr(base[v], name))
    assert np.all(np.isfinite(res.standard_errors))
    np.testing.assert_allclose(np.diag(res.correlation), 1.0, rtol=1e-12)


def test_search_reaches_the_basin_and_resumes(setup, tmp_path):
    """CMA-ES from the whole box (three free parameters) lowers the cost from its
    first generation and ends where refinement finds the truth; a search stopped
    after some generations and resumed from its checkpoint gives the same result."""
    _, _, obj, base, _ = setup
    space = identify.SearchSpace.of(("w_nm", "tau_vi", "z_nm"), obj.prepared.vehicles)
    key = jax.random.PRNGKey(3)
    full = identify.search(obj, space, base, key=key, population=8, generations=12)
    assert full.history[-1] < full.history[0]
    res = identify.refine(obj, space, base, full.x)
    np.testing.assert_allclose(res.x, space.read(base), rtol=1e-3)

    # Started at the truth, the search keeps it: the mean is a candidate.
    kept = identify.search(obj, space, base, key=key, population=8, generations=1,
                           mean=space.read(base), sigma=0.2)
    np.testing.assert_allclose(kept.x, space.read(base), rtol=1e-12)

    ckpt = tmp_path / "search.npz"
    stopped = identify.search(obj, space, base, key=key, population=8, generations=5,
                              checkpoint=ckpt)
    assert len(stopped.history) == 5
    resumed = identify.search(obj, space, base, key=key, population=8, generations=12,
                              checkpoint=ckpt)
    np.testing.assert_array_equal(resumed.u, full.u)
    assert resumed.history == full.history


def test_failed_members_cost_finite(setup):
    _, _, obj, base, space = setup
    u = space.coordinates(space.read(base))
    params = space.params(np.stack([u, np.full(4, np.nan)]), base)
    costs, ok = identify.population_cost(params, obj)
    assert bool(ok[0]) and not bool(ok[1])
    assert np.isfinite(costs[1]) and costs[1] > 1e3 * obj.reference_cost()
    r, J, ok_r, _ = identify.population_residuals(params, obj)
    assert not bool(ok_r[1]) and np.all(np.isfinite(r)) and np.all(np.isfinite(J))


def test_search_space():
    space = identify.SearchSpace.of(("q_delta", "T_t", "w_nm"), ("slow", "fast"),
                                    fixed_per_vehicle={"T_t": ("fast",)})
    assert space.columns == (("q_delta", "fast"), ("q_delta", "slow"), ("T_t", "slow"),
                             ("w_nm", None))
    x = np.array([0.1, 0.2, -0.3, 12.0])
    np.testing.assert_allclose(space.values(space.coordinates(x)), x, rtol=1e-14)
    u = np.array([0.3, 0.6, 0.2, 0.7])
    fd = (space.values(u + 1e-7) - space.values(u - 1e-7)) / 2e-7
    np.testing.assert_allclose(space.scale(u), fd, rtol=1e-7)
    # The box's corners map onto it exactly (a search ending on a bound starts the
    # refinement there).
    every = identify.SearchSpace.of(PARAM_NAMES, ("slow", "fast"))
    for end in (0.0, 1.0):
        every.check_inside(every.values(np.full(every.size, end)))
    with pytest.raises(ValueError, match="w_nm=50 is outside the search box"):
        space.check_inside([0.1, 0.2, -0.3, 50.0])
    with pytest.raises(ValueError, match="unknown parameter"):
        identify.SearchSpace.of(("nope",), ("fast",))


def test_jacobian_equals_the_jvps_of_its_columns(setup):
    """The residuals' Jacobian (batched tangents against one primal, the production
    path of the refinement) column by column against a plain ``jax.jvp`` of
    ``predict_experiment`` weighted the same way: a shared parameter moves both
    vehicles' trials, q_delta of one vehicle only its own."""
    _, _, obj, base, _ = setup
    every = parameter_columns(base)
    members = jax.tree.map(lambda x: jnp.stack([x, x]), base)
    _, J, ok, _ = identify.population_residuals(members, obj)
    assert np.all(ok)
    jvp = jax.jit(lambda q, t: jax.jvp(lambda x: {n: p.delta for n, p in
                                                  predict_experiment(x, obj.prepared).items()},
                                       (q,), (t,))[1])
    for col in (("q_delta", "fast"), ("tau_ve", None)):
        name, vehicle = col
        tangent = {u: jax.tree.map(jnp.zeros_like, p).replace(
            **{name: float(vehicle in (None, u))}) for u, p in base.items()}
        dy = obj.error_jacobians({n: d[:, None] for n, d in jvp(base, tangent).items()})
        rows = 0
        for n in obj.names:
            plain = np.asarray(dy[n][:, 0]) * np.sqrt(float(obj.weights[n]) / dy[n].shape[0])
            column = np.asarray(J[0, rows:rows + plain.size, every.index(col)])
            rows += plain.size
            assert np.abs(plain - column).max() <= 1e-12 * np.abs(plain).max(), (col, n)
            moves = vehicle is None or TRIALS[n].vehicle_name == vehicle
            assert (np.abs(plain).max() > 0) == moves, (col, n)


def test_population_prediction_compiles_once(setup):
    """``predict_population`` called again with the same shapes (an evolution
    strategy's loop) reuses its compiled program."""
    _, _, obj, base, _ = setup
    pop = jax.tree.map(lambda x: jnp.stack([x] * 3), base)
    predict_population(pop, obj.prepared)
    compiled = predict_population._cache_size()
    predict_population(jax.tree.map(lambda x: x * 1.01, pop), obj.prepared)
    assert predict_population._cache_size() == compiled
