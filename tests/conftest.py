"""Loaded by pytest before any test module: the CPU affinity, the XLA flags and
jaxdriver's CPU set-up must precede JAX's backend start."""

import os
import subprocess
import sys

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
# 79 s against 158 s). Its elemental emitters instead of the MLIR fusion emitters then
# take another 1.3-2.4x off a compile on one core (docs/performance.md). The HLO passes
# are the same and the results agree to rounding. A setting of the caller's own
# XLA_FLAGS takes precedence; the emitter flag is tried in a child process first, as an
# XLA that does not know a flag stops at its start. Set once, in the first process
# (the xdist workers inherit the environment).
def _xla_starts_with(flags: str) -> bool:
    child = [sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"]
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(child, env=env, capture_output=True, check=False).returncode == 0


_flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _flags:
    _flags += " --xla_backend_optimization_level=0"
_EMITTERS = " --xla_cpu_use_fusion_emitters=false"
if "xla_cpu_use_fusion_emitters" not in _flags and _xla_starts_with(_flags + _EMITTERS):
    _flags += _EMITTERS
os.environ["XLA_FLAGS"] = _flags.strip()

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
