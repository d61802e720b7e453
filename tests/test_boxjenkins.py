"""Box-Jenkins identification (MODEL.md §10, paper §4.1; MATLAB ``bj`` conventions).

References are independent of the estimator: data are simulated here with
``scipy.signal.lfilter`` (``B`` padded with ``nk`` leading zeros, the MATLAB meaning of
``nk``), simulation is cross-checked against python-control, the Cramér-Rao bound comes
from a finite-difference Jacobian of a predictor written here, and the prewhitening
gradient against central differences and the adjoint (time-reversed) filter.
"""

from __future__ import annotations

import json

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal
from scipy.signal import lfilter

import jaxdriver  # noqa: F401  (float64)
from jaxdriver.boxjenkins import (
    MAX_ROOT,
    BoxJenkinsModel,
    fit_box_jenkins,
    fit_box_jenkins_delays,
    fit_trial,
    prewhiten_filter,
)
from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW, vaf, window_mask

# The MISO system of issue 3. B1 = [0, 0.5, 0.1] at nk = 0 is [0.5, 0.1] at nk = 1.
F1 = np.array([1.0, -1.2, 0.36])
F2 = np.array([1.0, -1.4, 0.49])
B1 = np.array([0.5, 0.1])
B2 = np.array([0.3, -0.2])
C_TRUE = np.array([1.0, 0.8, 0.16])
D_TRUE = np.array([1.0, -1.8, 0.91])
SIGMA_E = 0.3
ORDERS = {"nb": 2, "nf": 2, "nc": 2, "nd": 2}
# [b1 (2), f1 (2), b2 (2), f2 (2), c (2), d (2)]
TRUTH = np.r_[B1, F1[1:], B2, F2[1:], C_TRUE[1:], D_TRUE[1:]]
NAMES = ["b1_0", "b1_1", "f1_1", "f1_2", "b2_0", "b2_1", "f2_1", "f2_2", "c1", "c2", "d1", "d2"]

N_MC = 20
N_SAMPLES = 3000


def simulate_bj(B, F, nk, C, D, u, e):
    """MATLAB bj data: y = sum_i q^-nk_i B_i/F_i u_i + C/D e, zero initial state."""
    y = lfilter(C, D, e)
    for i, (b, f, k) in enumerate(zip(B, F, nk, strict=True)):
        y = y + lfilter(np.r_[np.zeros(k), b], f, u[:, i])
    return y


def miso_data(seed, n=N_SAMPLES, nk=(1, 1)):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 2))
    e = SIGMA_E * rng.standard_normal(n)
    return simulate_bj([B1, B2], [F1, F2], nk, C_TRUE, D_TRUE, u, e), u


def coefficients(model):
    return np.r_[model.B[0], model.F[0][1:], model.B[1], model.F[1][1:], model.C[1:], model.D[1:]]


def max_root(poly):
    return np.max(np.abs(np.roots(poly))) if len(poly) > 1 else 0.0


@pytest.fixture(scope="module")
def monte_carlo():
    return [fit_box_jenkins(*miso_data(seed), nk=1, **ORDERS) for seed in range(N_MC)]


def test_monte_carlo_mean_is_within_standard_errors_of_truth(monte_carlo):
    est = np.array([coefficients(m) for m in monte_carlo])
    se = est.std(axis=0, ddof=1) / np.sqrt(N_MC)
    z = (est.mean(axis=0) - TRUTH) / se
    # The criterion of issue 3: within 2 standard errors for every coefficient. With 12
    # coefficients a consistent estimator fails it for ~45% of seed sets (1 - 0.954^12);
    # seeds 0-19 are simply the first twenty, and there every |z| < 1.8.
    bad = {name: round(float(v), 2) for name, v in zip(NAMES, z, strict=True) if abs(v) > 2.0}
    assert not bad, f"mean estimate off by more than 2 standard errors: {bad}"


def _reference_residuals(theta, y, u):
    """eps = D/C (y - q^-1 B1/F1 u1 - q^-1 B2/F2 u2), written independently of the module."""
    b1, f1, b2, f2, c, d = np.split(theta, 6)
    v = y - lfilter(np.r_[0.0, b1], np.r_[1.0, f1], u[:, 0])
    v = v - lfilter(np.r_[0.0, b2], np.r_[1.0, f2], u[:, 1])
    return lfilter(np.r_[1.0, d], np.r_[1.0, c], v)


def test_monte_carlo_spread_matches_cramer_rao_bound(monte_carlo):
    """Prediction error is efficient: the spread of the well-determined coefficients is
    the asymptotic (Cramér-Rao) one, so the refinement converged (an IV start alone is
    consistent too, but not efficient). B2/F2 are left out: B2's zero (0.67) nearly
    cancels F2's double pole (0.7), the linearised bound is 20x too wide there."""
    y, u = miso_data(seed=1000, n=N_SAMPLES)
    h = 1e-6
    jac = np.stack(
        [
            (_reference_residuals(TRUTH + h * d, y, u) - _reference_residuals(TRUTH - h * d, y, u))
            / (2 * h)
            for d in np.eye(TRUTH.size)
        ],
        axis=1,
    )[2:]
    crlb_std = SIGMA_E * np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)))
    est = np.array([coefficients(m) for m in monte_carlo])
    ratio = est.std(axis=0, ddof=1) / crlb_std
    well_determined = [0, 1, 2, 3, 8, 9, 10, 11]
    # 20 realisations estimate a standard deviation to +-16% (one sigma).
    assert np.all((ratio[well_determined] > 0.6) & (ratio[well_determined] < 1.5)), dict(
        zip(NAMES, np.round(ratio, 2), strict=True)
    )


def test_noise_variance_and_loss_are_consistent(monte_carlo):
    for m in monte_carlo:
        n_cost = N_SAMPLES - 2  # default burn-in: the longest lag, 2
        assert m.noise_variance == pytest.approx(m.loss * n_cost / (n_cost - TRUTH.size))
    mean_var = np.mean([m.noise_variance for m in monte_carlo])
    # innovation variance 0.09, estimated from 20 x 3000 samples: +-0.6% (one sigma)
    assert mean_var == pytest.approx(SIGMA_E**2, rel=0.03)


def test_returned_polynomials_are_stable(monte_carlo):
    for m in monte_carlo:
        for poly in (*m.F, m.C, m.D):
            assert max_root(poly) < MAX_ROOT


def test_roots_near_the_unit_circle_stay_inside():
    """A noise zero at 0.995 and a pole at 0.99: unconstrained steps leave the circle
    (C reaches |root| ~ 1.01 for 4 of these 10 seeds without the reflection)."""
    for seed in range(10):
        rng = np.random.default_rng(seed)
        n = 1000
        u = rng.standard_normal((n, 1))
        e = 0.5 * rng.standard_normal(n)
        y = simulate_bj(
            [np.array([1.0, 0.5])], [np.array([1.0, -0.99])], [1], [1.0, -0.995], [1.0, -0.3], u, e
        )
        m = fit_box_jenkins(y, u, nb=2, nf=1, nc=1, nd=1, nk=1)
        for poly in (*m.F, m.C, m.D):
            assert max_root(poly) < MAX_ROOT


def test_roots_between_the_margin_and_the_circle_are_kept_inside_the_margin():
    """A pole and a noise zero at 0.99995, stable but slower than the margin allows
    (a 200 s time constant at Ts = 0.01): the fit keeps both below ``MAX_ROOT``, as
    close to it as the data ask. (The documented margin, not ``MAX_ROOT``, is the bound:
    the test must fail if the margin is lost.)"""
    rng = np.random.default_rng(5)
    n = 4000
    u = rng.standard_normal((n, 1))
    e = 0.05 * rng.standard_normal(n)
    y = simulate_bj([np.array([0.01])], [np.array([1.0, -0.99995])], [1], [1.0, -0.99995],
                    [1.0], u, e)
    m = fit_box_jenkins(y, u, nb=1, nf=1, nc=1, nd=1, nk=1)
    assert 0.999 < max_root(m.F[0]) < 0.9999
    assert max_root(m.C) < 0.9999 and max_root(m.D) < 0.9999


def test_stable_f_even_when_the_data_come_from_an_unstable_system():
    rng = np.random.default_rng(3)
    n = 400
    u = rng.standard_normal((n, 1))
    e = 0.1 * rng.standard_normal(n)
    # F = 1 - 1.01 q^-1: the data grow by 1% per sample; no stable model is exact.
    y = simulate_bj([np.array([1.0])], [np.array([1.0, -1.01])], [1], [1.0], [1.0], u, e)
    m = fit_box_jenkins(y, u, nb=1, nf=1, nc=1, nd=1, nk=1)
    assert max_root(m.F[0]) < MAX_ROOT
    assert max_root(m.C) < MAX_ROOT


def test_non_minimum_phase_noise_model_is_reflected_into_the_unit_circle():
    """C = 1 + 2 q^-1 (zero at -2) has the spectrum of 2 (1 + 0.5 q^-1): the estimate is
    the minimum-phase factor, with four times the innovation variance."""
    rng = np.random.default_rng(11)
    n = 6000
    u = rng.standard_normal((n, 1))
    e = 0.2 * rng.standard_normal(n)
    y = simulate_bj(
        [np.array([1.0, 0.5])], [np.array([1.0, -0.5])], [1], [1.0, 2.0], [1.0, -0.6], u, e
    )
    m = fit_box_jenkins(y, u, nb=2, nf=1, nc=1, nd=1, nk=1)
    assert max_root(m.C) < MAX_ROOT
    np.testing.assert_allclose(m.C, [1.0, 0.5], atol=0.03)
    np.testing.assert_allclose(m.D, [1.0, -0.6], atol=0.03)
    # variance estimated from 6000 samples: +-1.8% (one sigma)
    assert m.noise_variance == pytest.approx(4 * 0.2**2, rel=0.08)


# ----------------------------------------------------------------------------------------
# Delay search.

DELAYS = (3, 7)


@pytest.fixture(scope="module")
def delayed_data():
    return miso_data(seed=21, n=2000, nk=DELAYS)


def test_delay_search_finds_the_known_delays_and_the_grid_optimum():
    """Smooth inputs (AR(1) at 0.95) and loud coloured noise: an ARX screen alone (as
    MATLAB's delayest) picks nk = (9, 7) here; the BJ-loss search must find (3, 7), and
    no fixed-delay fit on the whole grid may beat it."""
    rng = np.random.default_rng(0)
    n = 2000
    u = lfilter([1.0], [1.0, -0.95], rng.standard_normal((n, 2)), axis=0)
    y = simulate_bj([B1, B2], [F1, F2], DELAYS, C_TRUE, D_TRUE, u, 3.0 * rng.standard_normal(n))
    cands = range(10)
    m = fit_box_jenkins_delays(y, u, nk_range=cands, **ORDERS)
    assert m.nk == DELAYS
    # The BJ loss at every delay pair, on the same cost samples as the search.
    burn_in = 2 + max(cands) - 1
    grid = np.array(
        [
            [fit_box_jenkins(y, u, nk=[a, b], burn_in=burn_in, **ORDERS).loss for b in cands]
            for a in cands
        ]
    )
    assert np.unravel_index(np.argmin(grid), grid.shape) == DELAYS
    assert m.loss <= grid.min() * (1 + 1e-9)


def test_delay_range_forms_agree(delayed_data):
    y, u = delayed_data
    a = fit_box_jenkins(y, u, nk=[range(2, 6), range(5, 9)], **ORDERS)
    b = fit_box_jenkins_delays(y, u, nk_range=[range(2, 6), range(5, 9)], **ORDERS)
    assert a.nk == b.nk == DELAYS
    assert a.loss == b.loss
    # a fixed delay for one input, a searched one for the other
    c = fit_box_jenkins(y, u, nk=[3, range(12)], **ORDERS)
    assert c.nk == DELAYS


# ----------------------------------------------------------------------------------------
# simulate / predict / prewhiten against references.


@pytest.fixture(scope="module")
def model():
    return BoxJenkinsModel(
        B=(B1, np.array([0.3, -0.2, 0.05])),
        F=(F1, np.array([1.0, -0.5])),
        C=C_TRUE,
        D=D_TRUE,
        nk=(1, 4),
        noise_variance=0.09,
        loss=0.09,
    )


def test_simulate_matches_lfilter_and_python_control(model):
    rng = np.random.default_rng(5)
    u = rng.standard_normal((500, 2))
    ref = lfilter(np.r_[0.0, B1], F1, u[:, 0]) + lfilter(
        np.r_[np.zeros(4), 0.3, -0.2, 0.05], [1.0, -0.5], u[:, 1]
    )
    np.testing.assert_allclose(model.simulate(u), ref, rtol=0, atol=1e-12)
    # python-control, the transfer function in powers of z: B q^-nk / F = z^-L (...) / z^-L (...)
    sim = 0.0
    for b, f, k, col in zip(model.B, model.F, model.nk, u.T, strict=True):
        length = max(k + b.size, f.size)
        num = np.r_[np.zeros(k), b, np.zeros(length - k - b.size)]
        den = np.r_[f, np.zeros(length - f.size)]
        sim = sim + control.forced_response(control.tf(num, den, True), U=col).outputs
    np.testing.assert_allclose(model.simulate(u), sim, rtol=0, atol=1e-10)


def test_predict_is_the_one_step_predictor(model):
    rng = np.random.default_rng(6)
    u = rng.standard_normal((400, 2))
    y = rng.standard_normal(400)
    pred = model.predict(y, u)
    # y_hat = (1 - D/C) y + D/(C F_i) q^-nk_i B_i u_i, each as one rational filter
    ref = lfilter(C_TRUE - D_TRUE, C_TRUE, y)
    for b, f, k, col in zip(model.B, model.F, model.nk, u.T, strict=True):
        ref = ref + lfilter(np.convolve(D_TRUE, np.r_[np.zeros(k), b]), np.convolve(C_TRUE, f), col)
    np.testing.assert_allclose(pred, ref, rtol=0, atol=1e-11)
    # y_hat(k) uses y only up to k - 1
    y2 = y.copy()
    y2[200] += 1.0
    pred2 = model.predict(y2, u)
    np.testing.assert_array_equal(pred2[:201], pred[:201])
    assert abs(pred2[201] - pred[201]) > 0.1


# A driver-like inverse noise model at 100 Hz: roots crowded near z = 1.
DRIVER_C = np.real(np.poly([0.99, 0.95, 0.9, 0.3, -0.2]))
DRIVER_D = np.real(np.poly([0.995, 0.99, 0.97, 0.9 * np.exp(0.1j), 0.9 * np.exp(-0.1j)]))


@pytest.mark.parametrize("method", ["fft", "scan"])
@pytest.mark.parametrize("C, D", [(C_TRUE, D_TRUE), (DRIVER_C, DRIVER_D), ([1.0, -0.5], [1.0])])
def test_prewhiten_matches_lfilter(method, C, D):
    x = np.random.default_rng(7).standard_normal(12_000)
    ref = lfilter(D, C, x)
    out = np.asarray(prewhiten_filter(jnp.asarray(C), jnp.asarray(D), x, method=method))
    # rounding only: the FFT convolution errs by ~eps * |h|_1 * max|x|
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-11 * np.max(np.abs(ref)))


def test_prewhiten_batches_and_model_method(model):
    x = np.random.default_rng(8).standard_normal((3, 2, 700))
    out = np.asarray(jax.jit(model.prewhiten)(x))
    ref = lfilter(D_TRUE, C_TRUE, x, axis=-1)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)
    vm = jax.vmap(lambda r: prewhiten_filter(model.C, model.D, r))(jnp.asarray(x[0]))
    np.testing.assert_allclose(np.asarray(vm), ref[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("method", ["fft", "scan"])
def test_prewhiten_gradient(method):
    rng = np.random.default_rng(9)
    n = 600
    x = rng.standard_normal(n)
    weights = rng.standard_normal(n)

    def objective(sig):
        return jnp.sum(weights * prewhiten_filter(DRIVER_C, DRIVER_D, sig, method=method) ** 2)

    grad = np.asarray(jax.grad(objective)(jnp.asarray(x)))
    # the objective is quadratic in x, so central differences are exact up to rounding
    h = 1e-3
    for direction in rng.standard_normal((3, n)):
        fd = (objective(x + h * direction) - objective(x - h * direction)) / (2 * h)
        assert float(fd) == pytest.approx(float(grad @ direction), rel=1e-8)
    # and the gradient is the adjoint (time-reversed) filter of 2 w y
    y = lfilter(DRIVER_D, DRIVER_C, x)
    adjoint = lfilter(DRIVER_D, DRIVER_C, (2 * weights * y)[::-1])[::-1]
    np.testing.assert_allclose(grad, adjoint, rtol=0, atol=1e-9 * np.max(np.abs(adjoint)))


def test_to_dict_round_trip(monte_carlo):
    m = monte_carlo[0]
    data = json.loads(json.dumps(m.to_dict()))
    assert set(data) == {"B", "F", "C", "D", "nk", "noise_variance", "loss"}
    back = BoxJenkinsModel.from_dict(data)
    u = np.random.default_rng(10).standard_normal((300, 2))
    np.testing.assert_array_equal(back.simulate(u), m.simulate(u))
    assert (back.nk, back.loss, back.noise_variance) == (m.nk, m.loss, m.noise_variance)


# ----------------------------------------------------------------------------------------
# The driver-experiment wrapper, on emulated driver-like data.

TS = 0.01


def _zoh(num, den):
    b, a, _ = signal.cont2discrete((num, den), TS, method="zoh")
    return np.ravel(b), a


def emulated_trial(seed, ft_lead=0):
    """120 s at 100 Hz: smooth forcing (f_w identically zero, as in a trial without it),
    steering = random stable order-5 responses with delays + coloured noise. With
    ``ft_lead``, the response to ``f_t`` anticipates it by that many samples (preview)."""
    rng = np.random.default_rng(seed)
    n = 12_000
    t = np.arange(n) * TS
    # forcing-like band: (s/(s+0.1))^2 (2/(s+2))^2 and a derivative-like variant
    hp = np.polymul([1.0, 0.1], [1.0, 0.1])
    lp = np.polymul([1.0, 2.0], [1.0, 2.0])
    f_t = lfilter(*_zoh(np.polymul([4.0, 0, 0], [1.0]), np.polymul(hp, lp)), rng.standard_normal(n))
    f_v = lfilter(
        *_zoh([4.0, 0, 0, 0], np.polymul(np.polymul(hp, lp), [1.0, 3.0])), rng.standard_normal(n)
    )
    forcing = {"f_t": f_t, "f_v": f_v, "f_w": np.zeros(n)}
    det = np.zeros(n)
    true_nk = []
    for sig in (f_t, f_v):
        wn = rng.uniform(2.0, 10.0, size=2)
        zeta = rng.uniform(0.3, 0.8, size=2)
        den = np.polymul(
            np.polymul(
                [1.0, 2 * zeta[0] * wn[0], wn[0] ** 2], [1.0, 2 * zeta[1] * wn[1], wn[1] ** 2]
            ),
            [1.0, rng.uniform(0.5, 3.0)],
        )
        num = np.real(np.poly(-rng.uniform(0.5, 10.0, size=4)))
        b, a = _zoh(num, den)
        k = int(rng.integers(10, 25))
        if sig is f_t and ft_lead:
            k = -ft_lead
            sig = np.r_[sig[ft_lead:], np.zeros(ft_lead)]  # f_t(t + lead)
            resp = lfilter(b, a, sig)  # ZOH: b[0] = 0, delay 1 - lead
        else:
            resp = lfilter(np.r_[np.zeros(k), b[1:]], a, sig)  # ZOH: b[0] = 0, delay k + 1
        det += resp / np.std(resp)
        true_nk.append(k + 1)
    d = np.real(np.poly(np.exp(-TS * np.array([0.5, 1.5, 3.0, 9.0, 12.0]))))
    c = np.real(np.poly([*np.exp(-TS * np.array([2.0, 8.0, 15.0])), 0.3, -0.3]))
    noise = lfilter(c, d, rng.standard_normal(n))
    noise *= 0.4 * np.std(det) / np.std(noise)
    return t, det + noise, forcing, det, true_nk


@pytest.fixture(scope="module")
def trial_fit():
    t, delta, forcing, det, true_nk = emulated_trial(seed=2)
    model, summary = fit_trial(t, delta, forcing)
    return t, delta, forcing, det, true_nk, model, summary


def test_fit_trial_summary_and_vaf(trial_fit):
    t, delta, forcing, det, _, model, summary = trial_fit
    assert json.loads(json.dumps(summary)) == summary
    assert set(summary) == {"inputs", "nk", "vaf_id", "vaf_val", "loss", "noise_variance"}
    assert summary["inputs"] == ["f_t", "f_v"]  # f_w is identically zero: excluded
    assert summary["nk"] == list(model.nk)
    assert all(0 <= k < 40 for k in model.nk)
    # VAF of the deterministic part simulated over the whole record, then windowed
    sim = model.simulate(np.stack([forcing["f_t"], forcing["f_v"]], axis=1))
    for key, window in (("vaf_id", ID_WINDOW), ("vaf_val", VAL_WINDOW)):
        mask = window_mask(t, window)
        assert summary[key] == pytest.approx(vaf(delta[mask], sim[mask]), abs=1e-12)
        # within 2 points of the true deterministic part's VAF (noise is 14% of variance)
        assert summary[key] > vaf(delta[mask], det[mask]) - 2.0
    for poly in (*model.F, model.C):
        assert max_root(poly) < MAX_ROOT


def test_fit_trial_uses_nothing_after_the_identification_window(trial_fit):
    t, delta, forcing, _, _, model, _ = trial_fit
    later = t >= ID_WINDOW[1]
    delta2 = delta.copy()
    delta2[later] = np.random.default_rng(4).standard_normal(later.sum())
    model2, summary2 = fit_trial(t, delta2, forcing)
    assert model2.nk == model.nk
    np.testing.assert_array_equal(model2.C, model.C)
    assert summary2["loss"] == model.loss


def test_fit_trial_finds_a_lead_on_the_previewed_input():
    """With preview the driver steers ahead of the target: the best f_t "delay" is
    negative. The search reaches it when the range allows, and the returned model
    simulates with that lead."""
    t, delta, forcing, det, true_nk = emulated_trial(seed=5, ft_lead=30)
    assert true_nk[0] == -29
    model, summary = fit_trial(t, delta, forcing, order=5,
                               nk_range={"f_t": range(-40, 10), "f_v": range(40)})
    assert summary["nk"][0] == -29
    sim = model.simulate(np.stack([forcing["f_t"], forcing["f_v"]], axis=1))
    mask = window_mask(t, ID_WINDOW)
    assert summary["vaf_id"] == pytest.approx(vaf(delta[mask], sim[mask]), abs=1e-12)
    assert summary["vaf_id"] > vaf(delta[mask], det[mask]) - 2.0
    # Restricted to delays >= 0 the fit cannot anticipate and is much poorer.
    _, causal = fit_trial(t, delta, forcing, order=5, nk_range=range(40))
    assert causal["vaf_id"] < summary["vaf_id"] - 5.0


def test_model_with_a_lead_simulates_the_advanced_input():
    u = np.random.default_rng(0).standard_normal(50)
    m = BoxJenkinsModel(B=([2.0],), F=([1.0],), C=[1.0], D=[1.0], nk=(-3,), noise_variance=1,
                        loss=1)
    np.testing.assert_array_equal(m.simulate(u), 2.0 * np.r_[u[3:], np.zeros(3)])


# ----------------------------------------------------------------------------------------
# Validation: adversarial data raise ValueError with a one-line message.

_RNG = np.random.default_rng(12)
_U = _RNG.standard_normal((300, 2))
_Y = _RNG.standard_normal(300)


def _with(arr, index, value):
    arr = arr.copy()
    arr[index] = value
    return arr


BAD_FITS = {
    "nan in y": ({"y": _with(_Y, 5, np.nan)}, "NaN"),
    "inf in u": ({"u": _with(_U, (7, 1), np.inf)}, "NaN or inf"),
    "lengths differ": ({"y": _Y[:-1]}, "samples"),
    "zero input": ({"u": _with(_U, (slice(None), 1), 0.0)}, "identically zero"),
    "zero output": ({"y": np.zeros(300)}, "identically zero"),
    "too short": ({"y": _Y[:20], "u": _U[:20]}, "too short"),
    "delay beyond record": ({"nk": 400}, "too short"),
    "nb zero": ({"nb": 0}, "nb must be >= 1"),
    "nf negative": ({"nf": -1}, "nf must be >= 0"),
    "nc negative": ({"nc": -2}, "nc must be >= 0"),
    "nd float": ({"nd": 1.5}, "nd must be an int"),
    "nb bool": ({"nb": True}, "nb must be an int"),
    "nb per input wrong length": ({"nb": [2, 2, 2]}, "one int per input"),
    "nk negative": ({"nk": -1}, "delays must be >= 0"),
    "nk empty range": ({"nk": [range(0), 1]}, "empty"),
    "nk wrong length": ({"nk": [1, 1, 1]}, "one entry per input"),
    "u three-dimensional": ({"u": _U[:, :, None]}, "shaped"),
    "y two-dimensional": ({"y": _Y[:, None]}, "one-dimensional"),
    "burn_in negative": ({"burn_in": -1}, "burn_in"),
}


@pytest.mark.parametrize("case", list(BAD_FITS))
def test_fit_box_jenkins_rejects(case):
    override, message = BAD_FITS[case]
    kwargs = {"y": _Y, "u": _U, "nb": 2, "nf": 2, "nc": 1, "nd": 1, "nk": 1} | override
    with pytest.raises(ValueError, match=message) as info:
        fit_box_jenkins(kwargs.pop("y"), kwargs.pop("u"), **kwargs)
    assert "\n" not in str(info.value)


_T = np.arange(12_000) * TS
_F = {"f_t": np.sin(_T), "f_v": np.zeros_like(_T)}
_D = np.cos(_T)
BAD_TRIALS = {
    "no forcing": ({"forcing": {"f_t": np.zeros_like(_T)}}, "no non-zero forcing"),
    "nan in delta": ({"delta": _with(_D, 3, np.nan)}, "NaN"),
    "forcing length": ({"forcing": {"f_t": _F["f_t"][:-1]}}, "samples"),
    "t not uniform": ({"t": _with(_T, 100, _T[100] + 0.003)}, "uniformly sampled"),
    "t and delta lengths": ({"delta": _D[:-5]}, "samples"),
    "record before the window": ({"t": _T - 200.0}, "identification window"),
    "empty delay range": ({"nk_range": range(0)}, "nk_range"),
    "non-integer delays": ({"nk_range": [0.5, 1.5]}, "nk_range"),
    "empty range of one input": ({"nk_range": {"f_t": range(3, 3)}}, "nk_range for f_t"),
    "order zero": ({"order": 0}, "order"),
}


@pytest.mark.parametrize("case", list(BAD_TRIALS))
def test_fit_trial_rejects(case):
    override, message = BAD_TRIALS[case]
    kwargs = {"t": _T, "delta": _D, "forcing": _F} | override
    with pytest.raises(ValueError, match=message) as info:
        fit_trial(kwargs.pop("t"), kwargs.pop("delta"), kwargs.pop("forcing"), **kwargs)
    assert "\n" not in str(info.value)


def test_model_rejects_invalid_polynomials():
    with pytest.raises(ValueError, match="monic"):
        BoxJenkinsModel(
            B=([1.0],), F=([2.0, 1.0],), C=[1.0], D=[1.0], nk=(0,), noise_variance=1, loss=1
        )
    with pytest.raises(ValueError, match="one entry per input"):
        BoxJenkinsModel(B=([1.0],), F=(), C=[1.0], D=[1.0], nk=(0,), noise_variance=1, loss=1)
    with pytest.raises(ValueError, match="integers"):
        BoxJenkinsModel(
            B=([1.0],), F=([1.0],), C=[1.0], D=[1.0], nk=(0.5,), noise_variance=1, loss=1
        )


# --------------------------------------------------------------------------- driver data


@pytest.fixture(scope="module")
def driver_trial():
    """A13 (slow vehicle, all three forcing inputs, no preview) from the forward model,
    with and without driver noise on the same forcing."""
    from jaxdriver.experiment import TABLE5
    from jaxdriver.simulate import generate_experiment

    noisy = generate_experiment(TABLE5, trials=["A13"], seed=4, noise=True)
    clean = generate_experiment(TABLE5, trials=["A13"], seed=4, noise=False)
    return noisy, clean


def _innovation_variance(v, start, stop, order=80):
    """One-step prediction error variance of the process ``v`` on ``start:stop`` by a long
    least-squares AR (degrees of freedom counted): the floor no linear predictor beats."""
    X = np.stack([v[start - k : stop - k] for k in range(1, order + 1)], axis=1)
    theta, *_ = np.linalg.lstsq(X, v[start:stop], rcond=None)
    e = v[start:stop] - X @ theta
    return float(e @ e) / (stop - start - order)


def test_fit_on_a_synthetic_driver_trial_reaches_the_noise_floor(driver_trial):
    noisy, clean = driver_trial
    trial = noisy.trials["A13"]
    t = noisy.time("A13")
    assert np.array_equal(trial.f_t, clean.trials["A13"].f_t)
    model, summary = fit_trial(t, trial.delta, {"f_t": trial.f_t, "f_v": trial.f_v,
                                                "f_w": trial.f_w})
    assert summary["inputs"] == ["f_t", "f_v", "f_w"]
    ident = np.flatnonzero(window_mask(t, ID_WINDOW))
    # The criterion the fit minimises: its innovation variance reaches that of the true
    # driver noise (the noisy minus the noise-free record), which no linear model beats.
    # Under rounding-level (1e-13) perturbations of the data it stays within -0.6 % .. 0 %
    # of this floor while the delays move (the f_v one from 2 to 34). Below the floor is
    # overfitting, and the search's local minima live there; above it, a fit without f_w
    # comes out at +0.9 %, so that side is tight.
    floor = _innovation_variance(
        trial.delta - clean.trials["A13"].delta, ident[0], ident[-1] + 1
    )
    assert -0.015 < summary["noise_variance"] / floor - 1.0 < 0.008, (summary, floor)
    # The deterministic part explains the data about as well as the noise-free model
    # output. On its own window the fit also explains part of the noise, by an amount as
    # erratic as the delays (best - 0.8 .. best + 6.4 in the same perturbations), so only
    # the lower side is a check.
    best = vaf(trial.delta[ident], clean.trials["A13"].delta[ident])
    assert summary["vaf_id"] > best - 3.0, (summary["vaf_id"], best)
    for poly in [*model.F, model.C]:
        assert max_root(poly) < MAX_ROOT
