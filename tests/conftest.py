"""Loaded by pytest before any test module: the XLA flags and jaxdriver's CPU set-up (one
JAX device per core, single-threaded OpenBLAS) must precede JAX's backend start."""

import os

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

jaxdriver.configure_cpu()


@pytest.fixture(autouse=True, scope="module")
def _fresh_compilation_caches():
    """Each test module leaves empty compilation caches behind: every compiled program
    holds memory mappings, and the whole suite's together came near the kernel's limit
    per process (vm.max_map_count, 65530 here; XLA's compiler then crashed)."""
    yield
    jax.clear_caches()
