"""The closed-loop prediction against the dense reference (tests/dense_reference.py)
and against invariants: register padding, lag buckets, vmap, population split, driver
noise, the sequence tools. Continuity, derivatives and infeasible members:
test_derivatives.py."""

import dataclasses
import subprocess
import sys
import types
from pathlib import Path

import dense_reference as ref
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from helpers import (
    OTHER,
    TS,
    forcing,
    noise_rms_jit,
    predict_jit,
    random_params,
    reference_args,
    rel,
    setup,
)

from jaxdriver import closedloop, simulate
from jaxdriver.closedloop import _loop, _target_terms, trial_signals
from jaxdriver.experiment import TABLE5, TRIALS, Experiment, TrialData
from jaxdriver.lqg import DriverGains
from jaxdriver.plant import Sizes
from jaxdriver.sequences import doubling, markov_sequence, series_inverse, series_quotient

N = 1500  # 15 s: long enough for every transient, short enough for the reference


@pytest.mark.parametrize("table", [TABLE5, OTHER], ids=["table5", "other"])
@pytest.mark.parametrize("trial", ["A1", "A7", "A10", "A14"])
def test_prediction_matches_dense_reference(trial, table):
    p, cond, sig, kind = setup(trial, N, table)
    pred = predict_jit(p, cond, sig, kind, TS)
    d_ref = ref.delta_sim(*reference_args(trial, table), forcing(trial, N), TS)
    assert bool(pred.ok)
    assert rel(pred.delta, d_ref) < 1e-8


@pytest.mark.parametrize("trial", ["A5", "A14"])
def test_noise_rms_matches_dense_reference(trial):
    p, cond, _, kind = setup(trial, N)
    rms, ok = noise_rms_jit(p, cond, kind, TS)
    assert bool(ok)
    assert abs(float(rms) - ref.noise_rms(*reference_args(trial), TS)) < 1e-8 * float(rms)


def test_noisy_simulation_matches_reference_loop():
    trial = "A7"
    p, cond, sig, kind = setup(trial, N)
    rng = np.random.default_rng(3)
    n_p = round(TABLE5["T_p"] / TS)
    w = 0.3 * rng.normal(size=N)
    v = 0.5 * rng.normal(size=(N, n_p + 3))
    v_ours = np.zeros((N, kind.sizes.n_meas))
    v_ours[:, : n_p + 1], v_ours[:, -2:] = v[:, : n_p + 1], v[:, -2:]
    ours = jax.jit(_loop, static_argnums=(3, 4))(p, cond, sig, kind, TS,
                                                 noise=(jnp.asarray(w), jnp.asarray(v_ours)))
    theirs = ref.simulate_loop(*reference_args(trial), forcing(trial, N), TS,
                               process_noise=w, measurement_noise=v)
    assert rel(ours.delta, theirs["delta"]) < 1e-8


def test_short_lag_line_equals_the_whole_line():
    """The estimator on the shortest lag line that holds the relative delay (the
    simulation's lag buckets) gives the whole line's prediction: relative delays at a
    bucket's end, on and off the grid, just past it, and either channel the more
    delayed. On this trial without preview the short line also has the shorter
    register (14 entries instead of 33): the visual channel's lag at the bucket's end
    reads its last entry for the LQR."""
    p, cond, sig, kind = setup("A6", N)
    b = closedloop.lag_buckets(kind)[0]
    assert b < kind.sizes.n_long
    assert closedloop.register_sizes(kind, b)[0][1].n_reg < kind.sizes.n_reg
    whole_line = dataclasses.replace(kind, strategy=dataclasses.replace(kind.strategy,
                                                                        lag_lines=()))
    assert closedloop.lag_buckets(whole_line) == (kind.sizes.n_long,)
    short = lambda q: predict_jit(q, cond, sig, kind, TS)
    whole = lambda q: predict_jit(q, cond, sig, whole_line, TS)
    for lag in (0.0, b, b + 0.5, b + 1, -b + 0.5, -b, -b - 0.5):  # tau_ve - tau_vi
        q = p.replace(tau_vi=0.1 + max(-lag, 0) * TS, tau_ve=0.1 + max(lag, 0) * TS)
        a, w = short(q), whole(q)
        assert bool(a.ok) and bool(w.ok)
        assert rel(a.delta, np.asarray(w.delta)) < 1e-12, lag


def test_short_register_equals_the_whole_register():
    """The estimator on the shortest register that holds the member's preview points
    (the simulation's response registers) gives the whole register's prediction: at
    each register's last admissible point (the fractional point on its last entry),
    just past it, on the grid, and with a relative delay beyond the short lag line
    (the whole register, its core covariance extended from the short one)."""
    p, cond, sig, kind = setup("A14", N)
    short_line = closedloop.lag_buckets(kind)[0]
    registers = [nb for nb, _ in closedloop.register_sizes(kind, short_line)]
    assert len(registers) > 2
    whole_register = dataclasses.replace(kind, strategy=dataclasses.replace(
        kind.strategy, response_registers=1))
    assert len(closedloop.register_sizes(whole_register, short_line)) == 1
    short = lambda q: predict_jit(q, cond, sig, kind, TS)
    whole = lambda q: predict_jit(q, cond, sig, whole_register, TS)
    cases = [{"T_p": (nb - 3 + 0.4) * TS} for nb in registers[:-1]]
    cases += [{"T_p": (nb - 2) * TS} for nb in registers[:-1]]
    cases += [{"T_p": 0.5, "tau_vi": 0.1, "tau_ve": 0.25},
              {"T_p": 0.5, "tau_vi": 0.27, "tau_ve": 0.1}]
    for case in cases:
        q = p.replace(**case)
        a, w = short(q), whole(q)
        assert bool(a.ok) and bool(w.ok)
        assert rel(a.delta, np.asarray(w.delta)) < 1e-11, case


@pytest.mark.parametrize("trial", ["A3", "A6", "A14"])
def test_members_take_the_shortest_responses_that_hold_them(trial):
    """The branch a member's estimator runs: its register and the short lag line while
    its relative delay fits that line (a trial without target, whose register is empty,
    included), else the longer lag line with the whole register."""
    kind = setup(trial, N)[3]
    lengths = closedloop.lag_buckets(kind)
    registers = closedloop.register_sizes(kind, lengths[0])
    pick = lambda n_p, lag: int(closedloop.response_branch(registers, lengths, n_p, lag))
    n_ps = [nb - 3 for nb, _ in registers] if kind.sizes.n_reg else [10]
    for i, n_p in enumerate(n_ps):
        assert pick(n_p, 0) == pick(n_p, lengths[0]) == i
        assert pick(n_p, lengths[0] + 1) == len(registers)
    if len(registers) > 1:
        assert pick(registers[0][0] - 2, 0) == 1  # one point more: the next register


def test_register_padding_leaves_prediction_unchanged():
    p, cond, sig, kind = setup("A14", N)
    base = predict_jit(p, cond, sig, kind, TS).delta
    s = kind.sizes
    padded = dataclasses.replace(kind, sizes=Sizes(s.n_long + 4, s.n_prev + 5, s.n_reg + 12,
                                                   s.d_max + 3))
    sig_padded = trial_signals(cond, padded, sig.f_t, sig.f_v, sig.f_v_dot, sig.f_w, TS)
    assert rel(predict_jit(p, cond, sig_padded, padded, TS).delta, base) < 1e-10


def test_vmap_equals_loop():
    _, cond, sig, kind = setup("A1", 300)  # the length of the population test below
    pop = random_params(24, seed=1)
    batched = jax.jit(jax.vmap(lambda m: predict_jit(m, cond, sig, kind, TS)))(pop)
    for i in range(24):
        one = predict_jit(jax.tree.map(lambda x: x[i], pop), cond, sig, kind, TS)
        assert bool(one.ok) == bool(batched.ok[i])
        # Batched, the Riccati iteration runs until the slowest member converges: the
        # extra (converged) steps change the rounding, not the result.
        assert np.abs(np.asarray(batched.delta[i]) - one.delta).max() <= 1e-8 * (
            np.abs(np.asarray(one.delta)).max() + 1e-300)
    assert bool(np.all(batched.ok))


def test_grouped_experiment_equals_trial_by_trial():
    """predict_experiment runs a group's estimators one after the other and its closed
    loops vmapped: the same predictions as trial by trial, on a group of two trials with
    target of two vehicles (each with its own parameters and command response)."""
    names = ("A1", "A8")
    exp = Experiment(TS, {n: TrialData(TRIALS[n], **{k: forcing(n, N)[k] for k in
                                                     ("f_t", "f_v", "f_v_dot", "f_w")})
                          for n in names})
    prepared = simulate.prepare(exp)
    assert [g.names for g in prepared.groups] == [names]
    preds = jax.jit(simulate.predict_experiment)(
        simulate.params_by_vehicle(OTHER, prepared.vehicles), prepared)
    for n in names:
        one = predict_jit(*setup(n, N, OTHER), TS)
        assert bool(preds[n].ok) and bool(one.ok)
        assert rel(preds[n].delta, np.asarray(one.delta)) < 1e-12, n


SPLIT = """
import sys
import jax
import jaxdriver
jaxdriver.configure_cpu(devices=2)
sys.path.insert(0, sys.argv[1])
import numpy as np
from helpers import TS, predict_jit, random_params, setup
from jaxdriver.population import map_population
_, cond, sig, kind = setup("A1", 300)
out = jax.jit(lambda q: map_population(
    lambda m: predict_jit(m, cond, sig, kind, TS), q))(random_params(3, seed=2))
assert len(jax.devices()) == 2
np.save(sys.argv[2], np.asarray(out.delta))
"""


def test_population_split_over_devices_equals_the_loop(tmp_path):
    """map_population pads an uneven population over two devices and drops the pad.
    In a process of its own: the test processes have one device (conftest)."""
    out = tmp_path / "delta.npy"
    run = subprocess.run([sys.executable, "-c", SPLIT, str(Path(__file__).parent), str(out)],
                         capture_output=True, text=True, timeout=600, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    delta = np.load(out)
    assert delta.shape == (3, 300)
    _, cond, sig, kind = setup("A1", 300)
    pop = random_params(3, seed=2)
    for i in range(3):
        one = predict_jit(jax.tree.map(lambda x: x[i], pop), cond, sig, kind, TS)
        assert np.abs(delta[i] - one.delta).max() <= 1e-8 * np.abs(np.asarray(one.delta)).max()


def test_sequence_tools():
    rng = np.random.default_rng(0)
    A = 0.3 * rng.normal(size=(5, 5))
    C = rng.normal(size=(2, 5))
    B = np.random.default_rng(1).normal(size=(5, 3))
    for N in (1, 2, 37, 64, 300):  # below, at and between the baby-step block sizes
        R = np.asarray(markov_sequence(jnp.asarray(C), jnp.asarray(A), jnp.asarray(B), N))
        assert R.shape == (N, 2, 3)
        assert all(np.allclose(R[t], C @ np.linalg.matrix_power(A, t) @ B, rtol=1e-12,
                               atol=1e-14) for t in range(N))
    a = np.concatenate([[1.0], 0.5 * rng.normal(size=299) * 0.9 ** np.arange(299)])
    g = np.asarray(series_inverse(jnp.asarray(a), 300))
    assert np.abs(np.convolve(a, g)[:300] - np.eye(1, 300)[0]).max() < 1e-12
    e = rng.normal(size=300)
    for N in (1, 2, 37, 64, 299, 300):  # odd and even halves
        q = np.asarray(series_quotient(jnp.asarray(e), jnp.asarray(a), N))
        expected = scipy.signal.lfilter([1.0], a[:N], e[:N])  # e / a, term by term
        assert q.shape == (N,) and np.abs(q - expected).max() < 1e-12 * np.abs(expected).max()


@pytest.mark.parametrize("n_prev", [13, 16])
def test_target_terms_are_the_direct_sums(n_prev):
    """The look-ahead filter's columns by pairwise Horner and its anticausal taps from
    the rows ``kappa0 A^t`` against the sums written out: ``w_0 = sum_n A^n M_n``,
    ``x_corr = sum_{s>=1} A^s m_s`` with ``m_s = sum_{n>=s} M_n F0(n-s)``, and ``G(-s) =
    kappa0 sum_{n>=s} A^(n-s) M_n`` for ``s = S .. 1`` (padded and unpadded point
    counts)."""
    rng = np.random.default_rng(3)
    n = 9
    A = rng.normal(size=(n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))
    M = rng.normal(size=(n, n_prev + 2))
    kappa0 = rng.normal(size=n)
    F0 = rng.normal(size=50)
    gains = DriverGains(None, jnp.asarray(M), jnp.asarray(A), None, jnp.asarray(kappa0),
                        None, None)
    kind = types.SimpleNamespace(sizes=types.SimpleNamespace(n_prev=n_prev))
    b = 1 << (n_prev - 1).bit_length()
    w0, x_corr, taps = _target_terms(gains, kind, jnp.asarray(F0),
                                     doubling(jnp.asarray(kappa0)[None], jnp.asarray(A), b))
    P = [np.linalg.matrix_power(A, t) for t in range(n_prev)]
    w = [sum(P[k - s] @ M[:, k] for k in range(s, n_prev)) for s in range(n_prev)]
    m = [sum(M[:, k] * F0[k - s] for k in range(s, n_prev)) for s in range(n_prev)]
    assert rel(w0, w[0]) < 1e-12
    assert rel(x_corr, sum(P[s] @ m[s] for s in range(1, n_prev))) < 1e-12
    assert rel(taps, np.array([kappa0 @ w[s] for s in range(n_prev - 1, 0, -1)])) < 1e-12
