"""``import jaxdriver`` leaves the process alone; ``configure_cpu`` is the explicit set-up."""

import os
import subprocess
import sys

import jaxdriver as jd

PROBE = """
import os, json, sys
import jax
before = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "XLA_FLAGS")}
import jaxdriver
after = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "XLA_FLAGS")}
from jax._src import xla_bridge
started = xla_bridge.backends_are_initialized()
if sys.argv[1] == "configure":
    jaxdriver.configure_cpu(2)
print(json.dumps({"before": before, "after": after, "started": started,
                  "devices": jax.device_count(), "x64": jax.config.jax_enable_x64}))
"""


def probe(configure: bool) -> dict:
    import json

    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "OPENBLAS_NUM_THREADS", "JAX_NUM_CPU_DEVICES")}
    out = subprocess.run([sys.executable, "-c", PROBE, "configure" if configure else "-"],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_has_no_side_effects_but_float64():
    r = probe(False)
    assert r["before"] == r["after"] == {"OPENBLAS_NUM_THREADS": None, "XLA_FLAGS": None}
    assert not r["started"]  # importing starts no JAX backend: configure_cpu still can
    assert r["devices"] == 1 and r["x64"]


def test_configure_cpu_sets_devices_after_the_import():
    r = probe(True)
    assert r["devices"] == 2


def test_usable_cpus_counts_the_affinity_mask():
    n = jd.usable_cpus()
    assert 1 <= n <= (os.cpu_count() or 1)
    if hasattr(os, "sched_getaffinity"):
        assert n <= len(os.sched_getaffinity(0))
