"""The OpenBLAS matrix product (jaxdriver.blas) against numpy, under jit, vmap, lax.map
and the population's devices, its gradients against finite differences, and the
fall-back to XLA."""

import os
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdriver  # noqa: F401  (float64, devices)
from jaxdriver.blas import MIN_FLOPS, matmul
from jaxdriver.simulate import map_population

RNG = np.random.default_rng(7)


def uses_blas(fn, *args) -> bool:
    return "jaxdriver_dgemm" in str(jax.make_jaxpr(fn)(*args))


@pytest.mark.parametrize("m,k,n", [(60, 70, 80), (170, 123, 170), (49, 48, 48), (5, 3, 4),
                                   (200, 1, 300)])
def test_matmul_equals_numpy(m, k, n):
    a, b = RNG.standard_normal((m, k)), RNG.standard_normal((k, n))
    got = np.asarray(jax.jit(matmul)(a, b))
    np.testing.assert_allclose(got, a @ b, rtol=1e-12, atol=1e-12 * np.abs(a @ b).max())
    assert uses_blas(matmul, a, b) == (m * k * n >= MIN_FLOPS)


def test_matmul_under_vmap_and_map():
    a, b = RNG.standard_normal((3, 2, 60, 50)), RNG.standard_normal((3, 2, 50, 70))
    got = jax.jit(jax.vmap(jax.vmap(matmul)))(a, b)
    np.testing.assert_allclose(got, a @ b, rtol=1e-12, atol=1e-12)
    shared = jax.jit(jax.vmap(matmul, (0, None)))(a[0], b[0, 0])
    np.testing.assert_allclose(shared, a[0] @ b[0, 0], rtol=1e-12, atol=1e-12)
    mapped = jax.jit(lambda x: jax.lax.map(lambda y: matmul(y, b[0, 0]), x))(a[1])
    np.testing.assert_allclose(mapped, a[1] @ b[0, 0], rtol=1e-12, atol=1e-12)
    # Population members split over the devices (one per core), five for two devices.
    pop = jax.jit(lambda q: map_population(matmul, q, b[0, 0]))(a.reshape(6, 60, 50)[:5])
    np.testing.assert_allclose(pop, a.reshape(6, 60, 50)[:5] @ b[0, 0], rtol=1e-12,
                               atol=1e-12)


def test_matmul_gradient_against_finite_differences():
    a, b = RNG.standard_normal((60, 50)), RNG.standard_normal((50, 70))
    assert uses_blas(matmul, a, b)
    loss = lambda a, b: jnp.sum(jnp.sin(matmul(a, b)))
    ga, gb = jax.grad(loss, (0, 1))(a, b)
    ref = jax.grad(lambda a, b: jnp.sum(jnp.sin(a @ b)), (0, 1))(a, b)
    np.testing.assert_allclose(ga, ref[0], rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(gb, ref[1], rtol=1e-11, atol=1e-11)
    h = 1e-6
    for (i, j) in [(0, 0), (13, 41), (59, 49)]:
        e = np.zeros_like(a)
        e[i, j] = h
        fd = (loss(a + e, b) - loss(a - e, b)) / (2 * h)
        np.testing.assert_allclose(ga[i, j], fd, rtol=1e-6, atol=1e-8)
        e = np.zeros_like(b)
        e[j, i % 50] = h
        fd = (loss(a, b + e) - loss(a, b - e)) / (2 * h)
        np.testing.assert_allclose(gb[j, i % 50], fd, rtol=1e-6, atol=1e-8)


def test_switched_off_products_stay_in_xla():
    code = ("import jax, numpy as np, jaxdriver; from jaxdriver.blas import matmul; "
            "a = np.ones((60, 60)); "
            "print('jaxdriver_dgemm' in str(jax.make_jaxpr(matmul)(a, a)), "
            "float(matmul(a, a)[0, 0]))")
    env = {**os.environ, "JAXDRIVER_BLAS": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["False", "60.0"]


def test_worker_threads_keep_their_python_thread_state():
    # Each product from an XLA worker thread runs the handler in Python. Its thread
    # state must outlive the call (else every call creates and deletes one, with an
    # mmap of its frame stack): the handler pins it once per thread.
    from jaxdriver import blas

    a = RNG.standard_normal((4, 60, 60)) / 60

    def chain(x):
        return jax.lax.fori_loop(0, 50, lambda _, y: matmul(y, x), x)

    f = jax.jit(lambda q: map_population(chain, q))
    for _ in range(4):
        got = f(a)  # 4 x 4 members x 50 = 800 handler calls
    np.testing.assert_allclose(got[1], np.linalg.matrix_power(a[1], 51), rtol=1e-10,
                               atol=1e-14)
    pinned = blas._pinned_threads
    assert any(t != threading.main_thread().ident for t in pinned)  # workers ran it
    assert len(pinned) == len(set(pinned)) <= 16  # once per thread, not once per call
