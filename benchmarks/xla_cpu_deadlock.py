"""Reproducer: XLA's CPU runtime deadlocks on a vmapped Riccati doubling (jax 0.10.2),
the reason for ``jax<0.10`` in pyproject.toml.

The core Kalman DARE of a preview trial (register cut at 109 entries, 139 states) for
eight parameter sets of the search box, solved by ``riccati._sda`` under ``vmap``:
under jax/jaxlib 0.10.2 the program often never finishes, every thread idle (waiting on
the thunk executor's events); under 0.7.2, 0.8.3 and 0.9.2 it finishes in seconds
(docs/performance.md, "jax versions"). With 0.10.2,
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` let this program finish
(11 of 11 runs against 0 of 8), but the test suite still hung elsewhere (a population
split over two devices by ``shard_map``; an unbatched 600-sample prediction).

    python benchmarks/xla_cpu_deadlock.py            # defaults: may hang
    python benchmarks/xla_cpu_deadlock.py --workaround

Exits 0 when the solve finished within ``--timeout`` seconds, 1 when it hung.
"""

import argparse
import os
import subprocess
import sys

CHILD = """
import sys
sys.path.insert(0, {tests!r})
import jax, numpy as np
import jaxdriver
from helpers import TS, random_params, setup
from jaxdriver import riccati
from jaxdriver.lqg import core_dare_inputs
from jaxdriver.plant import driver_model
_, cond, _, kind = setup("A7", 10)
A, G, L = jax.vmap(lambda p: core_dare_inputs(driver_model(p, cond, kind, TS), kind.sizes,
                                              109))(random_params(8, seed=3))
solve = jax.jit(jax.vmap(lambda a, g, f: riccati._sda(a, g, f @ f.T, f)))
jax.block_until_ready(solve(A, G, L))
print("finished")
"""


def run(workaround: bool, timeout: float) -> bool:
    tests = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests")
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    if workaround:
        flags += " --xla_cpu_enable_concurrency_optimized_scheduler=false"
    env["XLA_FLAGS"] = flags.strip()
    try:
        out = subprocess.run([sys.executable, "-c", CHILD.format(tests=tests)], env=env,
                             capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return "finished" in out.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workaround", action="store_true",
                    help="turn XLA's concurrency-optimised scheduler off")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds (default 60)")
    args = ap.parse_args()
    ok = run(args.workaround, args.timeout)
    print("finished" if ok else f"hung (no result within {args.timeout:g} s)")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
