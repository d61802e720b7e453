"""Off-grid continuity, gradients against finite differences, and infeasible members
in a batch, on a preview trial (A14): one kind and length, so that the tests share two
compiled programs, the prediction and one vmapped prediction-and-gradient whose batch
holds both the gradient test's members and the infeasible ones (a separate unbatched
gradient cost ~190 s more of the test command on a slow machine). Apart from
test_simulate.py so that the two halves run on the two test workers side by side."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TS, predict_jit, rel, setup

from jaxdriver.experiment import PARAM_NAMES

GRAD_N = 600


@pytest.mark.parametrize("name", ["tau_vi", "tau_ve", "T_t", "T_p"])
def test_continuous_across_grid_points(name):
    p, cond, sig, kind = setup("A14", GRAD_N)
    grid_value = float(getattr(p, name))  # Table 5 values lie on the 0.01 s grid
    eps = 1e-9
    below, at, above = (predict_jit(p.replace(**{name: grid_value + d}), cond,
                                    sig, kind, TS).delta for d in (-eps, 0.0, eps))
    scale = np.abs(at).max()
    assert np.abs(above - below).max() < 1e-5 * scale
    assert np.abs(at - below).max() < 1e-5 * scale
    # A step of a tenth of a sample changes it visibly: the parameter does act.
    moved = predict_jit(p.replace(**{name: grid_value + 0.1 * TS}), cond, sig,
                        kind, TS).delta
    assert np.abs(moved - at).max() > 1e-4 * scale


GRID = ("tau_vi", "tau_ve", "T_t", "T_p")
OFF_GRID = {"tau_vi": 0.1637, "tau_ve": 0.1862, "T_t": -0.5531, "T_p": 0.8476}


@functools.cache
def batch_case():
    """A14 at Table 5 on and off the grid, and infeasible members, through one vmapped
    program (the prediction and the gradient of a weighted sum of it), so that the
    gradient and the infeasible-member tests share its compile. Members: on the grid,
    off it, q_delta = NaN (a broken member), on the grid again, q_delta = 0 (no
    steering cost: the LQR has no solution), tau_vi = 0.6 s (physical, but longer than
    the delay lines sized from the bounds)."""
    p, cond, sig, kind = setup("A14", GRAD_N)
    weights = jnp.asarray(np.random.default_rng(0).normal(size=GRAD_N))

    def loss(q):
        pred = predict_jit(q, cond, sig, kind, TS)
        return jnp.sum(weights * pred.delta), pred

    members = [p, p.replace(**OFF_GRID), p.replace(q_delta=np.nan), p,
               p.replace(q_delta=0.0), p.replace(tau_vi=0.6)]
    pop = jax.tree.map(lambda *x: jnp.stack(x), *members)
    (values, preds), grads = jax.jit(jax.vmap(jax.value_and_grad(loss, has_aux=True)))(pop)

    def scalar_loss(q):  # unbatched, the continuity tests' program
        return float(loss(q)[0])

    return members, scalar_loss, values, preds, grads


@pytest.mark.parametrize("off_grid", [False, True], ids=["on_grid", "off_grid"])
def test_gradient_matches_finite_differences(off_grid):
    members, loss, values, _, grads = batch_case()
    i = int(off_grid)
    p, grad = members[i], jax.tree.map(lambda x: x[i], grads)
    value = loss(p)
    assert abs(float(values[i]) - value) <= 1e-12 * abs(value)
    for name in PARAM_NAMES:
        x = float(getattr(p, name))
        # A relative step of 1e-5 balances truncation against rounding: at 1e-6 the
        # prediction's rounding moved central differences by up to 2e-5 (w_nm off the
        # grid, measured); at 1e-5 they came within 3e-7 of a fourth-order estimate.
        h = 1e-5 * max(abs(x), 0.01)

        def at(d, name=name, x=x):
            return loss(p.replace(**{name: x + d}))

        if off_grid or name not in GRID:
            fd = (at(h) - at(-h)) / (2 * h)
        else:
            # On the grid the delay interpolation has a kink (MODEL.md §9); the
            # gradient is the one-sided derivative into the cell [i, i+1).
            fd = (-3 * at(0.0) + 4 * at(h) - at(2 * h)) / (2 * h)
        g = float(getattr(grad, name))
        assert abs(g - fd) <= 1e-5 * abs(fd) + 1e-9, (name, g, fd)


def test_infeasible_members_are_flagged_and_do_not_poison_the_batch():
    members, _, _, preds, grads = batch_case()
    _, cond, sig, kind = setup("A14", GRAD_N)
    assert list(np.asarray(preds.ok)) == [True, True, False, True, False, False]
    assert np.all(np.isfinite(np.asarray(preds.delta)))
    good = predict_jit(members[0], cond, sig, kind, TS).delta
    assert rel(preds.delta[0], good) < 1e-12
    assert rel(preds.delta[3], good) < 1e-12
    assert all(np.all(np.isfinite(np.asarray(x))) for x in grads)
    # Members 0 and 1, beside the bad ones in the batch, match finite differences of the
    # unbatched loss (test_gradient_matches_finite_differences); the bad ones' are zero.
    for x in grads:
        assert float(x[3]) == float(x[0])
        assert float(x[2]) == float(x[4]) == float(x[5]) == 0.0
