"""CPU set-up for population work: one JAX device per usable core, single-threaded
OpenBLAS. An explicit call, never made at import (the CLI makes it)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax


def usable_cpus() -> int:
    """CPUs this process may use: its affinity mask, capped by a cgroup CPU quota
    (containers), at least 1."""
    try:
        count = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        count = os.cpu_count() or 1
    quota = _cgroup_quota()
    return max(1, min(count, quota) if quota else count)


def _cgroup_quota() -> int | None:
    """``ceil(quota / period)`` of the cgroup's CPU limit (v2 ``cpu.max``, v1
    ``cpu.cfs_quota_us``), or None without one."""
    try:
        text = Path("/sys/fs/cgroup/cpu.max").read_text().split()
        if text[0] != "max":
            return math.ceil(int(text[0]) / int(text[1]))
        return None
    except (OSError, ValueError, IndexError):
        pass
    try:
        quota = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        period = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return math.ceil(quota / period) if quota > 0 else None
    except (OSError, ValueError):
        return None


def configure_cpu(devices: int | None = None) -> int:
    """Set the process up to spread a population over the CPU cores
    (``map_population`` splits it over the JAX devices).

    - ``devices`` JAX CPU devices (default ``usable_cpus()``);
    - OpenBLAS (scipy's, which jaxlib's LAPACK calls use) single-threaded: its idle
      worker threads spin and would take the other cores.

    XLA's Eigen kernels stay multi-threaded: with ``--xla_cpu_multi_thread_eigen=false``
    XLA's compiler crashed (SIGSEGV) on the Jacobian of a 3-group experiment (jax
    0.9.2; docs/performance.md). The device count takes effect only before JAX's CPU
    backend starts (the first computation): call this right after ``import jaxdriver``.
    A device count the user set (``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES``) is left as it
    is.
    Without this call the package computes the same results, on one device.

    Returns the number of JAX devices the process will have.
    """
    import threadpoolctl

    threadpoolctl.threadpool_limits(1, user_api="blas")
    flags = os.environ.get("XLA_FLAGS", "")
    user_set = ("xla_force_host_platform_device_count" in flags
                or "JAX_NUM_CPU_DEVICES" in os.environ)
    if not user_set:
        try:
            jax.config.update("jax_num_cpu_devices", devices or usable_cpus())
        except RuntimeError:  # the backend is already running: keep its devices
            pass
    return len(jax.devices("cpu"))
