"""Loaded by pytest before any test module: jaxdriver's thread settings (single-threaded
OpenBLAS, one JAX device per core) must precede scipy's import to take effect."""

import os

import jax
import pytest

# The command's on-disk compilation cache (cli.compilation_cache_dir) stays off in the
# test processes, which call the command in-process; test_cli tries it in a subprocess.
os.environ.setdefault("JAXDRIVER_CACHE_DIR", "")

import jaxdriver  # noqa: F401


@pytest.fixture(autouse=True, scope="module")
def _fresh_compilation_caches():
    """Each test module leaves empty compilation caches behind: every compiled program
    holds memory mappings, and the whole suite's together came near the kernel's limit
    per process (vm.max_map_count, 65530 here; XLA's compiler then crashed)."""
    yield
    jax.clear_caches()
