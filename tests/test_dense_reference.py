"""Sanity tests of the dense reference (tests/dense_reference.py) against invariants,
closed forms, python-control, an independent Riccati solver and Monte Carlo."""

import control
import dense_reference as dr
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.signal as sig

FORCING = ("f_t", "f_v", "f_v_dot", "f_w")
# Table 2 trials used here: (W_t, W_v, W_w, vehicle, preview).
A1 = (1.58, 0.0, 0.0, "fast", False)
A7 = (0.79, 0.79, 0.79, "fast", True)
A10 = (0.0, 1.58, 0.0, "slow", True)
A14 = (1.11, 1.11, 1.11, "slow", True)


def coarse_params(vehicle_name):
    """Table 5 with the delays moved onto the Ts = 0.05 grid (T_p, T_t already are)."""
    return {**dr.table5(vehicle_name), "tau_vi": 0.15, "tau_ve": 0.2}


def trial_args(trial, params):
    W_t, W_v, W_w, name, preview = trial
    return params, dr.VEHICLES[name], W_t, W_v, W_w, preview


def forcing(trial, N, Ts, seed=0):
    W_t, W_v, W_w, name, _ = trial
    rng = np.random.default_rng(seed)
    return dr.generate_forcing(rng, W_t, W_v, W_w, dr.VEHICLES[name]["U"], N, Ts)


def freq_resp(ss, s):
    A, B, C, D = ss
    return (C @ np.linalg.solve(s * np.eye(len(A)) - A, B) + D)[0, 0]


# --------------------------------------------------------------------------- forcing


def test_forcing_filters_are_eqs_9_to_11():
    U = 10.0
    filt = dr.forcing_filters(U)
    for w in (0.05, 0.7, 3.0, 20.0):
        s = 1j * w
        h_t = (s / (s + 0.1)) ** 2 * (2 / (s + 2)) ** 2
        lp = (3 / (s + 3)) ** 2
        for key, h in (("t", h_t), ("v", lp * s * h_t), ("w", lp * s**2 / U * h_t)):
            assert freq_resp(filt[key], s) == pytest.approx(h, rel=1e-12)


def test_generate_forcing():
    Ts, N = 0.01, 6000
    sigs = forcing(A14, N, Ts)
    assert all(sigs[k].shape == (N,) and sigs[k][0] == 0.0 for k in FORCING)
    # f_v' from the filter state agrees with central differences of f_v to O(Ts^2) (2e-3
    # here; f_v''' jumps with the held noise), and is not itself a difference quotient.
    cd = (sigs["f_v"][2:] - sigs["f_v"][:-2]) / (2 * Ts)
    err = np.std(cd - sigs["f_v_dot"][1:-1]) / np.std(sigs["f_v_dot"])
    assert 1e-5 < err < 1e-2
    # The noise stream does not depend on the amplitudes; zero amplitude gives zero.
    only_t = forcing((1.11, 0.0, 0.0, "slow", True), N, Ts)
    np.testing.assert_array_equal(only_t["f_t"], sigs["f_t"])
    assert not only_t["f_v"].any() and not only_t["f_w"].any()


def test_forcing_variance_does_not_depend_on_ts():
    # Per-sample variance W^2 T_ref/Ts is one continuous intensity: the stationary output
    # variance of each filter changes with Ts only by the O(Ts) of holding the noise.
    def variance(Ts):
        out = {}
        for key, (Ad, Bd, C, _) in dr.discretize_forcing(40.0, Ts).items():
            X = sla.solve_discrete_lyapunov(Ad, Bd @ Bd.T * dr.T_REF / Ts)
            out[key] = (C @ X @ C.T)[0, 0]
        return out

    fine, coarse = variance(0.005), variance(0.01)
    for key in fine:
        assert coarse[key] == pytest.approx(fine[key], rel=2e-2)
        assert coarse[key] != pytest.approx(fine[key], rel=1e-6)


# --------------------------------------------------------------------------- plant


def test_grid_and_dimensions():
    Ts = 0.01
    p = dr.table5("slow")
    assert dr.grid(p, 1.11, True, Ts) == {"d_vi": 16, "d_ve": 19, "N_p": 85, "N_t": -55}
    # No preview, or no target: T_p = 0.1 s and T_t = 0 whatever the parameters say.
    assert dr.grid(p, 1.58, False, Ts) == {"d_vi": 16, "d_ve": 19, "N_p": 10, "N_t": 0}
    assert dr.grid(p, 0.0, True, Ts) == {"d_vi": 16, "d_ve": 19, "N_p": 10, "N_t": 0}
    A, B, G, C, Qn, Rn, c_e0 = dr.internal_model(*trial_args(A14, p), Ts)
    n = 26 + (16 + 85 + 1) + 2 * 16 + 2 * 19
    assert A.shape == (n, n) and B.shape == (n, 1) and G.shape == (n, 4)
    assert C.shape == (85 + 3, n) and Rn.shape == (88, 88) and c_e0.shape == (n,)
    np.testing.assert_array_equal(B[:, 0], G[:, 0])
    np.testing.assert_allclose(np.diag(Qn), np.array([0.32, 1.11, 1.11, 1.11]) ** 2)
    with pytest.raises(ValueError, match="multiple of Ts"):
        dr.grid({**p, "tau_vi": 0.155}, 1.11, True, Ts)


def test_vehicle_steady_state_yaw_gain():
    # Steady cornering of the single-track model: r = U delta_rw / (l + K U^2), with the
    # understeer term K = m (b C_r - a C_f) / (l C_f C_r).
    for name in ("fast", "slow"):
        veh = dr.VEHICLES[name]
        A, B, _, _ = dr._world_continuous(veh, dr.table5(name))
        v_w = np.linalg.solve(A[:2, :2], -A[:2, dr.IDELTA])  # per unit handwheel angle
        l = veh["l_f"] + veh["l_r"]
        K = (
            veh["m"]
            * (veh["l_r"] * veh["C_r"] - veh["l_f"] * veh["C_f"])
            / (l * veh["C_f"] * veh["C_r"])
        )
        assert v_w[1] == pytest.approx(veh["U"] / veh["G"] / (l + K * veh["U"] ** 2), rel=1e-12)
        assert B[dr.IDDELTA, dr.IN_U] == 10.0**2


def test_internal_model_equals_world_without_forcing():
    # With no forcing the internal model is the world plus delay lines: the measurements
    # C x(k) equal z(k) built from the world's delayed outputs (target 0), for any u.
    Ts, N = 0.01, 400
    args = trial_args(A14, dr.table5("slow"))
    g = dr.grid(args[0], args[2], args[5], Ts)
    A, B, _, C, _, _, c_e0 = dr.internal_model(*args, Ts)
    Adw, Bdw, Cdw, _ = dr.world(args[1], args[0], Ts)
    u = np.random.default_rng(1).standard_normal(N)
    x, xw = np.zeros(len(A)), np.zeros(dr.N_WORLD)
    out, z_model = np.zeros((N, 5)), np.zeros((N, len(C)))
    for k in range(N):
        out[k] = Cdw @ xw
        z_model[k] = C @ x
        assert c_e0 @ x == pytest.approx(-out[k, dr.OY], rel=1e-12, abs=1e-15)
        x = A @ x + B[:, 0] * u[k]
        xw = Adw @ xw + Bdw[:, dr.IN_U] * u[k]

    def lagged(o, d):
        return np.r_[np.zeros(d), out[: N - d, o]]

    n = np.arange(g["N_p"] + 1)
    z_world = np.column_stack(
        [-lagged(dr.OY, g["d_vi"]) - p * args[1]["U"] * Ts * lagged(dr.OPSI, g["d_vi"]) for p in n]
        + [lagged(dr.OAVE, g["d_ve"]), lagged(dr.OWVE, g["d_ve"])]
    )
    scale = np.abs(z_world).max(axis=0)
    assert scale.min() > 0
    np.testing.assert_allclose(z_model / scale, z_world / scale, rtol=0, atol=1e-12)


def test_internal_model_forcing_paths_closed_form():
    # With u = 0 the tyres see nothing: y = int f_v + U int int f_w, psi = int f_w,
    # a_ve = H_oto (f_v' + U f_w), w_ve = H_scc f_w, and the register holds ft~ delayed.
    Ts, N, U = 0.01, 3000, 10.0
    params = dr.table5("slow")
    g = dr.grid(params, 1.0, True, Ts)
    A, _, G, C, _, _, c_e0 = dr.internal_model(params, dr.VEHICLES["slow"], 1, 1, 1, True, Ts)
    # The filters straight from eqs. 9-11 (not from dr.forcing_filters).
    poly = lambda *roots: np.poly(np.array(roots, dtype=float))
    den_t, den_vw = poly(-0.1, -0.1, -2, -2), poly(-0.1, -0.1, -2, -2, -3, -3)
    filt = {
        "t": ([4, 0, 0], den_t),
        "v": ([36, 0, 0, 0], den_vw),
        "w": ([36 / U, 0, 0, 0, 0], den_vw),
    }
    s, one = [1.0, 0.0], [1.0]
    oto, scc = (dr.OTO_NUM, dr.OTO_DEN), (dr.SCC_NUM, dr.SCC_DEN)

    def cascade(*tfs):
        num, den = one, one
        for b, a in tfs:
            num, den = np.polymul(num, np.ravel(b)), np.polymul(den, a)
        return num, den

    noise = np.random.default_rng(2).standard_normal(N)
    reg0 = int(np.argmax(c_e0))  # register entry ft~(k)
    d_ve = g["d_ve"]
    cases = {  # input column -> {row selector: transfer function from that white noise}
        1: {"y": cascade(filt["v"], (one, s)), "a_ve": cascade(oto, filt["v"], (s, one))},
        2: {
            "y": cascade(filt["w"], (U, [1, 0, 0])),
            "psi": cascade(filt["w"], (one, s)),
            "a_ve": cascade(oto, filt["w"], (U, one)),
            "w_ve": cascade(scc, filt["w"]),
        },
        3: {"ft": cascade(filt["t"])},
    }
    for col, expected in cases.items():
        x = np.zeros((N, len(A)))
        for k in range(N - 1):
            x[k + 1] = A @ x[k] + G[:, col] * noise[k]
        # The continuous part leads the state in the documented order (v, w, y, psi, ...).
        got = {
            "y": x[:, dr.IY],
            "psi": x[:, dr.IPSI],
            "a_ve": x @ C[-2],
            "w_ve": x @ C[-1],
            "ft": x[:, reg0],
        }
        lag = {"y": 0, "psi": 0, "a_ve": d_ve, "w_ve": d_ve, "ft": g["N_p"] + 1}
        for key, tf in expected.items():
            Ad, Bd, Cd, Dd, _ = sig.cont2discrete(sig.tf2ss(*tf), Ts, method="zoh")
            want = sig.dlsim((Ad, Bd, Cd, Dd, Ts), noise)[1][:, 0]
            want = np.r_[np.zeros(lag[key]), want[: N - lag[key]]]
            np.testing.assert_allclose(
                got[key],
                want,
                rtol=0,
                atol=1e-9 * np.abs(want).max(),
                err_msg=f"w column {col}, {key}",
            )


# --------------------------------------------------------------------------- gains


def sda_dare(A, B, Q, R, iters=80):
    """Independent DARE solver (structure-preserving doubling, Chu et al. 2005)."""
    n = len(A)
    Ak, Gk, Hk = A, B @ np.linalg.solve(R, B.T), Q
    for _ in range(iters):
        W = np.eye(n) + Gk @ Hk
        Wi_A, Wi_G = np.linalg.solve(W, Ak), np.linalg.solve(W, Gk)
        Ak, Gk, Hk = Ak @ Wi_A, Gk + Ak @ Wi_G @ Ak.T, Hk + Ak.T @ Hk @ Wi_A
        if np.abs(Ak).max() < 1e-300:
            break
    return (Hk + Hk.T) / 2


@pytest.mark.parametrize(
    "Ts, params, trial",
    [
        (0.05, coarse_params("slow"), A14),
        (0.05, coarse_params("fast"), A1),
        (0.01, dr.table5("fast"), A7),
    ],
)
def test_gains(Ts, params, trial):
    args = trial_args(trial, params)
    A, B, G, C, Qn, Rn, c_e0 = dr.internal_model(*args, Ts)
    K, M = dr.gains(*args, Ts)
    q = params["q_delta"]
    Q = np.outer(c_e0, c_e0)
    # Independent solvers for both Riccati equations.
    X = sda_dare(A, B, Q, np.array([[q]]))
    K_sda = np.linalg.solve(q + B.T @ X @ B, B.T @ X @ A)
    P = sda_dare(A.T, C.T, G @ Qn @ G.T, Rn)
    M_sda = P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn)
    np.testing.assert_allclose(K, K_sda, rtol=0, atol=1e-8 * np.abs(K).max())
    np.testing.assert_allclose(M, M_sda, rtol=0, atol=1e-8 * np.abs(M).max())
    # Closed-loop regulator and (current) estimator are stable.
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1
    assert np.abs(np.linalg.eigvals(A - A @ M @ C)).max() < 1
    if Ts == 0.05:  # python-control (its dlqe gain is the predictor gain A M)
        K_c, _, _ = control.dlqr(A, B, Q, q)
        L_c, P_c, _ = control.dlqe(A, G, C, Qn, Rn)
        np.testing.assert_allclose(K, K_c, rtol=0, atol=1e-10 * np.abs(K).max())
        np.testing.assert_allclose(A @ M, L_c, rtol=0, atol=1e-10 * np.abs(L_c).max())
        np.testing.assert_allclose(P, P_c, rtol=0, atol=1e-8 * np.abs(P_c).max())


# --------------------------------------------------------------------------- closed loop


@pytest.mark.parametrize(
    "Ts, params, trial, T",
    [
        (0.01, dr.table5("slow"), A14, 40.0),  # preview, negative target shift
        (0.01, dr.table5("fast"), A1, 20.0),  # no preview
        (0.01, dr.table5("slow"), A10, 20.0),  # no target
        (0.05, {**coarse_params("fast"), "tau_vi": 0.0, "tau_ve": 0.0}, A7, 60.0),  # no delays
    ],
)
def test_dlsim_matches_loop(Ts, params, trial, T):
    N = round(T / Ts)
    sigs = forcing(trial, N, Ts)
    args = trial_args(trial, params)
    d = dr.delta_sim(*args, sigs, Ts)
    d_loop = dr.delta_sim_loop(*args, sigs, Ts)
    assert d.shape == (N,) and d[0] == 0.0 and np.abs(d).max() > 1e-3
    np.testing.assert_allclose(d, d_loop, rtol=0, atol=1e-10 * np.abs(d).max())


def test_longer_register_same_steering():
    # Unmeasured register entries beyond the preview horizon change nothing (MODEL.md §7).
    Ts, N = 0.05, 800
    args = trial_args(A14, coarse_params("slow"))
    sigs = forcing(A14, N, Ts)
    d = dr.delta_sim_loop(*args, sigs, Ts)
    model = dr.internal_model(*args, Ts, register_extra=6)
    d_long = dr.simulate_loop(*args, sigs, Ts, model=model)["delta"]
    np.testing.assert_allclose(d_long, d, rtol=0, atol=1e-10 * np.abs(d).max())


@pytest.mark.parametrize("name", ["fast", "slow"])
def test_tracks_target_and_rejects_disturbances(name):
    # Precise senses, no delays, cheap steering: y follows ft~ with no lag ...
    Ts, N, burn = 0.01, 3000, 1000
    params = {
        **dr.table5(name),
        "V_a": 1e-3,
        "V_w": 1e-3,
        "V_p": 1e-3,
        "tau_vi": 0.0,
        "tau_ve": 0.0,
        "T_t": 0.0,
        "q_delta": 1e-5,
    }
    target = (1.58, 0.0, 0.0, name, True)
    sigs = forcing(target, N, Ts, seed=1)
    y = dr.simulate_loop(*trial_args(target, params), sigs, Ts)["y"][burn:]
    f_t = sigs["f_t"][burn:]
    assert np.std(y - f_t) < 0.05 * np.std(f_t)
    lags = np.arange(-10, 11)
    xcorr = [np.dot(y[10 + lag : len(y) - 10 + lag], f_t[10:-10]) for lag in lags]
    assert lags[np.argmax(xcorr)] == 0
    # ... and holds y far closer to 0 against disturbances than not steering at all.
    disturb = (0.0, 1.58, 1.58, name, True)
    sigs = forcing(disturb, N, Ts, seed=1)
    y_cl = dr.simulate_loop(*trial_args(disturb, params), sigs, Ts)["y"][burn:]
    passive = {**params, "q_delta": 1e9}
    y_passive = dr.simulate_loop(*trial_args(disturb, passive), sigs, Ts)["y"][burn:]
    assert np.std(y_cl) < 0.4 * np.std(y_passive)


def test_noise_rms_matches_monte_carlo():
    # Stochastic runs of the per-step loop against the Lyapunov solve, on the Ts = 0.05 grid
    # (n = 61) so that 4000 s fit in a few seconds. From the closed loop's autocovariance,
    # the relative standard error of an RMS estimated over T seconds is about
    # 0.03 sqrt(200 s / T): 0.7 % here, so 3 % is > 4 sigma while a wrong noise scaling
    # (a factor sqrt(Ts/T_ref) = 2.2, or a missing channel: -20 % / -35 %) fails by far.
    Ts, T, burn = 0.05, 4000.0, 1000
    params = coarse_params("slow")
    args = trial_args(A14, params)
    N = round(T / Ts)
    model = dr.internal_model(*args, Ts)
    gain = dr.lqg_gains(*model, params["q_delta"])
    rng = np.random.default_rng(5)
    w = params["W"] * np.sqrt(dr.T_REF / Ts) * rng.standard_normal(N)
    v_std = (
        np.sqrt(dr.T_REF / Ts)
        * np.r_[np.full(model[3].shape[0] - 2, params["V_p"]), params["V_a"], params["V_w"]]
    )
    v = v_std * rng.standard_normal((N, len(v_std)))
    quiet = {k: np.zeros(N) for k in FORCING}

    def mc_rms(**noise):
        out = dr.simulate_loop(*args, quiet, Ts, model=model, gain=gain, **noise)
        return np.sqrt(np.mean(out["delta"][burn:] ** 2))

    assert mc_rms(process_noise=w, measurement_noise=v) == pytest.approx(
        dr.noise_rms(*args, Ts), rel=0.03
    )
    # The measurement-noise path alone (closed_loop's B_v) against the same loop.
    cl = dr.closed_loop(*args, Ts, model=model, gain=gain)
    X = sla.solve_discrete_lyapunov(cl["A"], cl["B_v"] @ model[5] @ cl["B_v"].T)
    assert mc_rms(measurement_noise=v) == pytest.approx(
        np.sqrt(cl["c_delta"] @ X @ cl["c_delta"]), rel=0.03
    )
