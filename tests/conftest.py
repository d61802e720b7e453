"""Loaded by pytest before any test module: jaxdriver's thread settings (single-threaded
OpenBLAS, one JAX device per core) must precede scipy's import to take effect."""

import jaxdriver  # noqa: F401
