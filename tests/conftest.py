"""Loaded by pytest before any test module: the CPU affinity, the XLA flags and
jaxdriver's CPU set-up must precede JAX's backend start."""

import os

# One core per test process (the two xdist workers take one each; pytest_configure
# below), hence one JAX device and one thread in XLA's CPU pool. jaxlib 0.10's batched
# LAPACK kernels split their batch over that pool and block a pool thread until it is
# done: with two threads, two such kernels at once wait for each other for ever
# (benchmarks/xla_cpu_deadlock.py). The package's programs batch no LAPACK call, but
# the tests vmap the solvers over samples of the search box; with one thread the
# kernels run their batch inline (jaxlib 0.9's batched SVD blocks even then: hence
# jax>=0.10.2). The population split over two devices is tested in a process of its
# own (test_simulate.py).

# The tests compile far more than they run: XLA's CPU backend without LLVM's
# optimisations compiles in about half the time, and runs about 2x slower (A7's
# prediction: 22 s against 48 s to compile, 0.2 s against 0.1 s to run; a gradient
# 79 s against 158 s). The HLO passes are the same and the results agree to rounding.
# An optimisation level of the caller's own XLA_FLAGS takes precedence.
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_backend_optimization_level=0").strip()

import jax
import pytest

# The command's on-disk compilation cache (cli.compilation_cache_dir) stays off in the
# test processes, which call the command in-process; test_cli tries it in a subprocess.
os.environ.setdefault("JAXDRIVER_CACHE_DIR", "")

import jaxdriver  # noqa: E402


def pytest_configure(config):
    """Before any test module is collected, in each process that runs tests (an xdist
    worker, whose id is known from here on, or a run without workers): its core, then
    jaxdriver's CPU set-up (one device, by that affinity). The xdist controller runs no
    test and keeps every core, for the workers it starts."""
    worker = getattr(config, "workerinput", {}).get("workerid")
    if worker is None and (config.getoption("numprocesses", None) or 0):
        return
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[int((worker or "gw0")[2:]) % len(cpus)]})
    jaxdriver.configure_cpu()


@pytest.fixture(autouse=True, scope="module")
def _fresh_compilation_caches():
    """Each test module leaves empty compilation caches behind: every compiled program
    holds memory mappings, and the whole suite's together came near the kernel's limit
    per process (vm.max_map_count, 65530 here; XLA's compiler then crashed)."""
    yield
    jax.clear_caches()
