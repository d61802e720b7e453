"""Off-grid continuity, gradients against finite differences, and infeasible members
in a batch, on a preview trial (A14): one kind and length, so that the tests share the
compiled prediction and gradient. Apart from test_simulate.py so that the two halves
run on the two test workers side by side."""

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


@functools.lru_cache(maxsize=None)
def gradient_case():
    """A14, Table 5, and a weighted sum of its prediction with the jitted gradient:
    one compile for the on- and off-grid cases."""
    p, cond, sig, kind = setup("A14", GRAD_N)
    weights = jnp.asarray(np.random.default_rng(0).normal(size=GRAD_N))

    def loss(q):
        return jnp.sum(weights * predict_jit(q, cond, sig, kind, TS).delta)

    return p, loss, jax.jit(jax.grad(loss))


@pytest.mark.parametrize("off_grid", [False, True], ids=["on_grid", "off_grid"])
def test_gradient_matches_finite_differences(off_grid):
    p, loss, grad_fn = gradient_case()
    if off_grid:
        p = p.replace(tau_vi=0.1637, tau_ve=0.1862, T_t=-0.5531, T_p=0.8476)
    grad = grad_fn(p)
    for name in PARAM_NAMES:
        x = float(getattr(p, name))
        # A relative step of 1e-5 balances truncation against rounding: at 1e-6 the
        # prediction's rounding moved central differences by up to 2e-5 (w_nm off the
        # grid, measured); at 1e-5 they came within 3e-7 of a fourth-order estimate.
        h = 1e-5 * max(abs(x), 0.01)

        def at(d):
            return float(loss(p.replace(**{name: x + d})))

        if off_grid or name not in GRID:
            fd = (at(h) - at(-h)) / (2 * h)
        else:
            # On the grid the delay interpolation has a kink (MODEL.md §9); the
            # gradient is the one-sided derivative into the cell [i, i+1).
            fd = (-3 * at(0.0) + 4 * at(h) - at(2 * h)) / (2 * h)
        g = float(getattr(grad, name))
        assert abs(g - fd) <= 1e-5 * abs(fd) + 1e-9, (name, g, fd)




def test_infeasible_members_are_flagged_and_do_not_poison_the_batch():
    p0, _, grad_fn = gradient_case()  # A14: the gradient test's loss and program
    _, cond, sig, kind = setup("A14", GRAD_N)
    pop = jax.tree.map(lambda x: jnp.stack([x] * 5), p0)
    # q_delta = 0: no steering cost, the LQR has no solution; NaN: a broken member;
    # tau_vi = 0.6 s: physical, but longer than the delay lines sized from the bounds.
    pop = pop._replace(q_delta=pop.q_delta.at[1].set(jnp.nan).at[3].set(0.0),
                       tau_vi=pop.tau_vi.at[4].set(0.6))
    batch = jax.vmap(predict_jit, in_axes=(0, None, None, None, None))
    out = batch(pop, cond, sig, kind, TS)
    assert list(np.asarray(out.ok)) == [True, False, True, False, False]
    assert np.all(np.isfinite(np.asarray(out.delta)))
    good = predict_jit(p0, cond, sig, kind, TS).delta
    assert rel(out.delta[0], good) < 1e-12
    assert rel(out.delta[2], good) < 1e-12
    g = jax.vmap(grad_fn)(pop)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
    for x, x0 in zip(g, grad_fn(p0)):
        assert abs(float(x[2]) - float(x0)) <= 1e-8 * abs(float(x0)) + 1e-300
        assert float(x[1]) == float(x[3]) == float(x[4]) == 0.0
