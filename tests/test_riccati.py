"""The SDA Riccati solver against scipy and python-control, invariants, the implicit
adjoint against finite differences, and failure as a flag."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from helpers import OTHER, TS, random_params, rel, setup

from jaxdriver import riccati
from jaxdriver.experiment import TABLE5
from jaxdriver.lqg import (
    core_dare_inputs,
    core_filter,
    driver_gains,
    filter_covariance,
    register_buckets,
)
from jaxdriver.plant import N_PLANT, core_states, driver_model, h_times, phi_times
from jaxdriver.riccati import (
    kalman_gain,
    lqr_gain,
    riccati_map,
    solve_dare,
    solve_dare_factored,
)


def random_system(seed, n=7, m=2, p=3):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 1.2 / max(abs(np.linalg.eigvals(A)))  # open loop unstable
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    Q = C.T @ C + 1e-3 * np.eye(n)
    R = np.diag(rng.uniform(0.5, 2.0, m))
    return A, B, C, Q, R


@pytest.mark.parametrize("seed", range(5))
def test_lqr_matches_scipy_and_control(seed):
    A, B, _, Q, R = random_system(seed)
    K, ok = lqr_gain(*map(jnp.asarray, (A, B, Q, R)))
    X = sla.solve_discrete_are(A, B, Q, R)
    K_ref = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    K_ctl, X_ctl, _ = control.dlqr(A, B, Q, R)
    assert bool(ok)
    assert rel(K, K_ref) < 1e-9
    assert rel(K, K_ctl) < 1e-9
    sol = solve_dare(jnp.asarray(A), jnp.asarray(B @ np.linalg.solve(R, B.T)), jnp.asarray(Q))
    assert rel(sol.X, X) < 1e-9 and rel(sol.X, X_ctl) < 1e-9
    assert max(abs(np.linalg.eigvals(A - B @ np.asarray(K)))) < 1


@pytest.mark.parametrize("seed", range(5))
def test_kalman_matches_scipy_and_control(seed):
    A, B, C, _, _ = random_system(seed)
    rng = np.random.default_rng(100 + seed)
    Qn = np.diag(rng.uniform(0.1, 1.0, B.shape[1]))
    Rn = np.diag(rng.uniform(0.1, 1.0, C.shape[0]))
    M, P, ok = kalman_gain(*map(jnp.asarray, (A, B, Qn, C, 1 / np.diag(Rn))))
    P_ref = sla.solve_discrete_are(A.T, C.T, B @ Qn @ B.T, Rn)
    # python-control wants G QN G' exactly symmetric: pass G = B Qn^1/2, QN = I.
    L_ctl, P_ctl, _ = control.dlqe(A, B @ np.sqrt(Qn), C, np.eye(B.shape[1]), Rn)
    M_ref = P_ref @ C.T @ np.linalg.inv(C @ P_ref @ C.T + Rn)
    assert bool(ok)
    assert rel(P, P_ref) < 1e-9 and rel(P, P_ctl) < 1e-9
    assert rel(M, M_ref) < 1e-9
    assert rel(A @ np.asarray(M), L_ctl) < 1e-9  # control's L is the predictor gain A M
    # Estimation error dynamics are stable.
    assert max(abs(np.linalg.eigvals(A - A @ np.asarray(M) @ C))) < 1


def live_states(model, sizes):
    """States the estimate of the command depends on: the core and the lag-line slots up
    to the more-delayed channel's lag (the slots beyond are never read)."""
    long = N_PLANT + 4
    r = min(int(model.rel_lag), sizes.n_long)
    slots = [long + member * sizes.n_long + k for member in range(2) for k in range(r)]
    return np.sort(np.r_[core_states(sizes), np.asarray(slots, int)])


# Jitted: run eagerly, the register switch closes over the model's values and compiles
# anew for every parameter set.
gains_jit = jax.jit(lambda p, cond, kind: driver_gains(driver_model(p, cond, kind, TS),
                                                       p.q_delta, kind.sizes), static_argnums=2)


@pytest.mark.parametrize("trial", ["A7", "A1", "A10"])
@pytest.mark.parametrize("table", ["table5", "other"])
def test_driver_plant_gains_match_scipy(trial, table):
    p, cond, sig, kind = setup(trial, 100, table=TABLE5 if table == "table5" else OTHER)
    model = jax.tree.map(np.asarray, driver_model(p, cond, kind, TS))
    gains = gains_jit(p, cond, kind)
    assert bool(gains.ok)
    assert bool(model.visual_first) == (table == "table5")  # both channel orders
    # Kalman filter on the whole state by scipy: drop masked preview points (zero
    # precision).
    keep = model.precision > 0
    C, Rn = model.H[keep], np.diag(1 / model.precision[keep])
    Qf = model.Gam @ model.Qn @ model.Gam.T
    P = sla.solve_discrete_are(model.Phi.T, C.T, Qf, Rn)
    M = P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn)
    live = live_states(model, kind.sizes)
    assert rel(np.asarray(gains.M)[live][:, keep], M[live]) < 1e-9
    assert np.all(np.asarray(gains.M)[:, ~keep] == 0)
    # The rows left out do not reach the command: the estimator's Markov parameters
    # kappa0 A_bar^t M equal those of the filter with scipy's gain.
    M_full = np.zeros_like(np.asarray(gains.M))
    M_full[:, keep] = M
    A_full = (np.eye(M.shape[0]) - M_full @ model.H) @ model.Phi
    row_new, row_ref = np.asarray(gains.kappa0), np.asarray(gains.kappa0)
    for t in range(200):
        assert rel(row_new @ np.asarray(gains.M), row_ref @ M_full) < 1e-9, t
        row_new, row_ref = row_new @ np.asarray(gains.A_bar), row_ref @ A_full
    # Residual and stability of the filter's own dynamics.
    Gi = (C.T / np.diag(Rn)) @ C
    res = np.asarray(riccati_map(jnp.asarray(P), jnp.asarray(model.Phi.T), jnp.asarray(Gi),
                                 jnp.asarray(Qf))) - P
    assert np.abs(res).max() < 1e-12 * np.abs(P).max()
    assert max(abs(np.linalg.eigvals(np.asarray(gains.A_bar)))) < 1
    # LQR on the full state, by scipy (a tiny state cost keeps it well posed there).
    Bu = model.Gam[:, :1]
    Q = np.outer(model.e0, model.e0)
    X = sla.solve_discrete_are(model.Phi, Bu, Q, np.array([[float(p.q_delta)]]))
    K = np.linalg.solve(float(p.q_delta) + Bu.T @ X @ Bu, Bu.T @ X @ model.Phi)[0]
    assert rel(gains.K, K) < 1e-9
    assert max(abs(np.linalg.eigvals(model.Phi - np.outer(Bu[:, 0], np.asarray(gains.K))))) < 1


@pytest.mark.parametrize("trial", ["A7", "A1", "A3"])
def test_filter_by_channels_equals_the_dare_on_the_whole_state(trial):
    """Reorganised innovations (a DARE on the core state and Riccati steps over the
    relative delay) against SDA on the whole base-time state, on the states that matter,
    for parameter sets across the search box (either channel the more delayed,
    fractional delays)."""
    _, cond, _, kind = setup(trial, 10)
    pop = random_params(6, seed=5)
    firsts = set()
    for i in range(6):
        p = jax.tree.map(lambda x: x[i], pop)
        model = driver_model(p, cond, kind, TS)
        firsts.add(bool(model.visual_first))
        sol = solve_dare(model.Phi.T, (model.H.T * model.precision) @ model.H,
                         model.Gam @ model.Qn @ model.Gam.T)
        P, ok = jax.jit(filter_covariance, static_argnums=1)(model, kind.sizes)
        assert bool(ok) and bool(sol.ok)
        live = np.ix_(*(live_states(model, kind.sizes),) * 2)
        # Two routes to one covariance through ill-conditioned DAREs (rho(Ac) up to
        # ~0.9999): rounding amplified by ~1/(1 - rho^2) ~ 1e4 puts them ~1e-12 apart,
        # up to 1.2e-11 on one machine of CI's kind; the bound has a margin of 4 over it.
        assert rel(np.asarray(P)[live], np.asarray(sol.X)[live]) < 5e-11
    assert firsts == {True, False}


def test_short_register_filter_equals_the_whole_register():
    """The core DARE with the register cut after the measured points, extended by the
    target filter's prediction, is the DARE on the whole register, for every register
    length (bucket) of a preview trial, at its shortest admissible point count (the
    fractional point on its last entry) and with the full points on and off the grid."""
    p0, cond, _, kind = setup("A7", 10)
    buckets = register_buckets(kind.sizes, kind.strategy.core_registers)
    assert len(buckets) > 2 and buckets[-1] == kind.sizes.n_prev + 1
    filter_at = jax.jit(core_filter, static_argnums=(1, 2))  # one compile a length
    checked = 0
    for nb in buckets[:-1]:
        for T_p in ((nb - 3 + 0.4) * TS, (nb - 5) * TS):
            if not 0.1 <= T_p <= 1.2:
                continue
            model = driver_model(p0.replace(T_p=T_p), cond, kind, TS)
            assert int(model.n_p) + 3 <= nb
            short, ok_s = filter_at(model, kind.sizes, nb)
            ref, ok_w = filter_at(model, kind.sizes, kind.sizes.n_reg)
            assert bool(ok_s) and bool(ok_w)
            assert rel(short, ref) < 1e-11, (nb, T_p)
            checked += 1
    assert checked >= 2 * (len(buckets) - 2)


def test_structured_products_are_the_dense_ones():
    """The structured ``Phi @ X`` (plant columns and shift gathers) and ``H @ X`` (the
    shared sight rows and the register entries) are the dense products, for either
    channel on the longer lag line, with preview, target only and no target."""
    for trial in ("A7", "A1", "A3"):
        _, cond, _, kind = setup(trial, 10)
        X = np.random.default_rng(0).normal(size=(kind.sizes.n_state, 7))
        for table in (TABLE5, OTHER):
            p, _, _, _ = setup(trial, 10, table=table)
            model = driver_model(p, cond, kind, TS)
            Phi = model.Phi
            assert np.abs(np.asarray(phi_times(Phi, kind.sizes, X) - Phi @ X)).max() < 1e-14
            for H, aligned in ((model.H, False), (model.H_aligned, True)):
                HX = h_times(model, kind.sizes, jnp.asarray(X), aligned)
                assert np.abs(np.asarray(HX - H @ X)).max() < 1e-13


def perturb(M, rng, symmetric=False):
    """A stack of matrices with each entry moved at rounding level (1e-15, relative)."""
    E = rng.normal(size=M.shape)
    if symmetric:
        E = E + np.swapaxes(E, 1, 2)
    return jnp.asarray(np.asarray(M) * (1 + 1e-15 * E))


def test_driver_plant_filter_is_stable_across_the_search_box():
    """The Kalman DARE on the driver plant (its core state, what filter_covariance
    solves), for parameter sets across the search box
    (some of them ill-conditioned: precise canals, cheap steering): the residual is at
    rounding, and data perturbed at rounding level (1e-15) move the solution by less
    than 1e-10 (SDA on the whole state: ~4e-12). A solver that gives up the doubling's stability fails
    this although its residuals look fine: one that truncated the doubled matrix to
    its slow subspace and finished on a small DARE (1.7x faster) moved by 0.7-3e-9."""
    _, cond, _, kind = setup("A1", 10)
    pop = random_params(8, seed=3)
    (nb,) = register_buckets(kind.sizes, kind.strategy.core_registers)

    def inputs(p):  # the DARE that filter_covariance solves
        return core_dare_inputs(driver_model(p, cond, kind, TS), kind.sizes, nb)

    A, G, L = jax.vmap(inputs)(pop)
    H = L @ jnp.swapaxes(L, 1, 2)
    solve = jax.jit(jax.vmap(lambda a, g, f: solve_dare_factored(a, g, f).X))
    X = np.asarray(solve(A, G, L))
    rng = np.random.default_rng(0)
    Xp = np.asarray(solve(perturb(A, rng), perturb(G, rng, True), perturb(L, rng)))
    for i in range(len(X)):
        scale = np.linalg.norm(X[i])
        res = np.asarray(riccati_map(jnp.asarray(X[i]), A[i], G[i], H[i])) - X[i]
        assert np.linalg.norm(res) < 1e-12 * scale
        assert np.linalg.norm(Xp[i] - X[i]) < 1e-10 * scale


@pytest.mark.parametrize("seed", range(3))
def test_factored_start_equals_the_dense_doubling(seed):
    """H given by a low-rank factor (the first doubling steps on the factor): the same
    solution as dense SDA and scipy, and the gradient to the factor is that of H = L L'."""
    A, B, C, _, _ = random_system(seed, n=40, m=3, p=6)
    L = np.random.default_rng(seed).normal(size=(40, 2))
    G = C.T @ np.diag(np.random.default_rng(7).uniform(0.5, 2.0, 6)) @ C
    At, Gt, Lt = map(jnp.asarray, (A.T, G, L))
    fac = solve_dare_factored(At, Gt, Lt)
    dense = solve_dare(At, Gt, Lt @ Lt.T)
    ref = sla.solve_discrete_are(A.T, C.T, L @ L.T,
                                 np.linalg.inv(np.diag(np.random.default_rng(7).uniform(
                                     0.5, 2.0, 6))))
    assert bool(fac.ok) and bool(dense.ok)
    assert rel(fac.X, np.asarray(dense.X)) < 1e-12
    assert rel(fac.X, ref) < 1e-9
    W = np.random.default_rng(1).normal(size=(40, 40))
    g_fac = jax.grad(lambda f: jnp.sum(solve_dare_factored(At, Gt, f).X * W))(Lt)
    g_dense = jax.grad(lambda f: jnp.sum(solve_dare(At, Gt, f @ f.T).X * W))(Lt)
    assert rel(g_fac, np.asarray(g_dense)) < 1e-10


def test_gradient_matches_finite_differences():
    A, B, _, Q, R = random_system(3, n=5, m=1)
    G = B @ np.linalg.solve(R, B.T)
    W = np.random.default_rng(0).normal(size=A.shape)

    def f(a, q):
        return jnp.sum(solve_dare(a, jnp.asarray(G), q).X * W)

    gA, gQ = jax.grad(f, argnums=(0, 1))(jnp.asarray(A), jnp.asarray(Q))
    h = 1e-6
    for (i, j) in [(0, 0), (1, 3), (4, 2)]:
        E = np.zeros_like(A)
        E[i, j] = h
        fd = (f(jnp.asarray(A + E), jnp.asarray(Q)) - f(jnp.asarray(A - E), jnp.asarray(Q))) / (2 * h)
        assert abs(gA[i, j] - fd) <= 1e-6 * abs(fd)
        Es = E + E.T
        fd = (f(jnp.asarray(A), jnp.asarray(Q + Es)) - f(jnp.asarray(A), jnp.asarray(Q - Es))) / (2 * h)
        assert abs(np.sum(np.asarray(gQ) * Es / h) - fd) <= 1e-6 * abs(fd)


def test_failure_is_a_flag_not_nan():
    A, B, _, Q, R = random_system(1)
    As = jnp.stack([jnp.asarray(A), jnp.full_like(jnp.asarray(A), jnp.nan), jnp.asarray(A)])
    Rs = jnp.stack([jnp.asarray(R), jnp.asarray(R), 0 * jnp.asarray(R)])  # R = 0: no solution
    K, ok = jax.vmap(lqr_gain, in_axes=(0, None, None, 0))(As, jnp.asarray(B), jnp.asarray(Q), Rs)
    assert list(np.asarray(ok)) == [True, False, False]
    X = jax.vmap(solve_dare, in_axes=(0, None, None))(
        As, jnp.asarray(B @ B.T), jnp.asarray(Q)).X
    assert np.all(np.isfinite(np.asarray(X)))
    g = jax.grad(lambda a: jnp.sum(jax.vmap(solve_dare, in_axes=(0, None, None))(
        a, jnp.asarray(B @ B.T), jnp.asarray(Q)).X))(As)
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("early, fits", [(1, True), (2, False)])
def test_low_rank_finish_tries_again_one_dense_step_later(early, fits):
    """Started before ``A_k`` has lost the shift lines' rank (Table 5, preview filter:
    rank ~60 at k = 6, ~28 at k = 7, the factor has 40 columns), the factor does not
    fit. One step early, it fits after one more dense step; two steps early it does not
    fit then either, and the dense steps go on. Either way: dense doubling's solution."""
    p, cond, _, kind = setup("A7", 10)
    model = driver_model(p, cond, kind, TS)
    nb = next(b for b in register_buckets(kind.sizes, kind.strategy.core_registers) if b >= int(model.n_p) + 3)
    A, G, L = core_dare_inputs(model, kind.sizes, nb)
    n = A.shape[0]
    k_switch = int(np.ceil(np.log2(n)))
    assert riccati.LOW_RANK == 40 and n // 3 >= 40

    @jax.jit
    def run(A, G, L):
        k0 = 0
        while 3 * L.shape[1] <= 2 * n:  # as riccati._sda does
            A, G, L = riccati._sda_factored_step(A, G, L)
            k0 += 1
        state = (k0, A, G, L @ L.T, jnp.asarray(jnp.inf))
        state = jax.lax.fori_loop(k0, k_switch - early, lambda _, s: riccati._dense_step(s),
                                  state)
        X, used = riccati._low_rank_finish(state, riccati.LOW_RANK)
        dense = jax.lax.while_loop(riccati._not_done, riccati._dense_step, state)[3]
        return X, used, dense, state[1]

    X, used, X_dense, A_start = run(A, G, L)
    sv = np.linalg.svd(np.asarray(A_start), compute_uv=False)
    assert np.sum(sv > 1e-13 * sv[0]) > riccati.LOW_RANK  # the first try cannot fit
    assert bool(used) == fits
    assert np.linalg.norm(np.asarray(X - X_dense)) < 1e-10 * np.linalg.norm(np.asarray(X_dense))


def test_low_rank_finish_equals_the_dense_doubling():
    """The last doubling steps with A_k in low rank (``riccati._low_rank_finish``) on the
    driver's preview filter, for parameter sets across the search box and the
    shortest, a middle and the longest register length that has them (each length a
    compile of its own): the factor fits and is used, the residual is at
    rounding, the solution is dense doubling's, and data perturbed at rounding level
    move it by < 2e-11 (dense doubling: up to ~3e-12; the small DARE with the factor's
    scale in V instead of U: up to 8e-11, so the bound is tighter than above). With too small
    a rank the factor does not fit and the dense steps go on: the same solution (on the
    whole register)."""
    _, cond, _, kind = setup("A7", 10)
    pop = random_params(8, seed=3)
    rng = np.random.default_rng(0)
    def sda(rank=None):
        return jax.jit(jax.vmap(lambda a, g, f: riccati._sda(a, g, f @ f.T, f, rank=rank)))

    low, dense, too_small = sda(), sda(10**6), sda(12)
    lengths = [nb for nb in register_buckets(kind.sizes, kind.strategy.core_registers)
               if nb + 30 >= 3 * riccati.MIN_LOW_RANK]
    assert len(lengths) >= 6
    for nb in (lengths[0], lengths[len(lengths) // 2], lengths[-1]):
        A, G, L = jax.vmap(lambda p, nb=nb: core_dare_inputs(
            driver_model(p, cond, kind, TS), kind.sizes, nb))(pop)
        X, used = low(A, G, L)
        X_dense, used_dense = dense(A, G, L)
        assert np.all(used) and not np.any(used_dense)
        if nb == lengths[-1]:  # the fallback once (a compile a length)
            X_small, used_small = too_small(A, G, L)
            assert not np.any(used_small)
            assert rel(X_small, np.asarray(X_dense)) < 1e-14
        Xp, _ = low(perturb(A, rng), perturb(G, rng, True), perturb(L, rng))
        H = L @ jnp.swapaxes(L, 1, 2)
        for i in range(len(X)):
            scale = np.linalg.norm(X_dense[i])
            res = np.asarray(riccati_map(X[i], A[i], G[i], H[i]) - X[i])
            assert np.linalg.norm(res) < 1e-12 * scale
            assert np.linalg.norm(np.asarray(X[i] - X_dense[i])) < 2e-11 * scale
            assert np.linalg.norm(np.asarray(Xp[i] - X[i])) < 2e-11 * scale


def test_stein_low_rank_finish_equals_smith_doubling():
    """The Stein equation ``L = Ac L Ac' + Q`` of the DARE's tangents (``solve_stein``)
    on the preview filter's closed loop (rho ~ 0.99988), for parameter sets across the
    search box: the doubled ``Ac^(2^k)`` fits its low-rank factor, so the r x r finish
    runs, and the solution is dense Smith doubling's (numpy, 60 steps) with a residual
    at rounding. (scipy's solve_discrete_lyapunov is the less accurate here: residuals
    up to 1e-12, 3e-9 off both.)"""
    _, cond, _, kind = setup("A7", 10)
    pop = random_params(3, seed=5)
    nb = register_buckets(kind.sizes, kind.strategy.core_registers)[-1]
    k_switch = int(np.ceil(np.log2(nb + 30)))
    Q = np.random.default_rng(2).normal(size=(nb + 30, nb + 30))
    Q = Q + Q.T

    @jax.jit
    def run(p):
        A, G, L = core_dare_inputs(driver_model(p, cond, kind, TS), kind.sizes, nb)
        Ac = riccati.closed_loop(solve_dare_factored(A, G, L).X, A, G)
        Ak = jnp.linalg.matrix_power(Ac, 2**k_switch)
        fits = riccati._low_rank_factor(Ak, riccati._finish_rank(Ac.shape[0]))[2]
        return Ac, riccati.solve_stein(Ac, jnp.asarray(Q)), fits

    for i in range(3):
        Ac, Lam, fits = map(np.asarray, run(jax.tree.map(lambda x: x[i], pop)))
        assert bool(fits)
        Ak, ref = Ac, Q.copy()
        for _ in range(60):
            ref, Ak = ref + Ak @ ref @ Ak.T, Ak @ Ak
        assert rel(Lam, ref) < 1e-10
        assert np.linalg.norm(Ac @ Lam @ Ac.T + Q - Lam) < 2e-12 * np.linalg.norm(Lam)
