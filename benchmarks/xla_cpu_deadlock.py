"""Reproducer: XLA's CPU runtime deadlocks on a vmapped Riccati doubling (jax 0.10.2).

The core Kalman DARE of a preview trial (register cut at 109 entries, 139 states) for
eight parameter sets of the search box, solved by ``riccati._sda`` under ``vmap``:
under jax/jaxlib 0.10.2 on a 2-core machine the program usually never finishes, every
thread idle; under 0.7.2, 0.8.3 and 0.9.2 it finishes in seconds.

The mechanism (native stacks of a hung run, gdb): jaxlib 0.10's LAPACK kernels split a
batch of matrices over XLA's intra-op thread pool (``ParallelBatchMap`` in
``jaxlib/cpu/lapack_kernels.cc``) and block the calling thread, itself a thread of that
pool, until the chunks are done. Two such kernels at once (here ``dgesdd`` and
``dtrsm`` of the vmapped doubling) hold both threads of a 2-core pool, each waiting for
chunks queued behind the other. With one thread in the pool (a one-core affinity mask)
the kernels run their batch inline and the program finishes. jaxdriver's own programs
call LAPACK on single matrices only (populations run member by member,
``map_population``; the Jacobian's tangents share one primal), so they are not
affected; vmapping the solvers over parameter sets is (the tests, which do, run one
core per process: tests/conftest.py).

    python benchmarks/xla_cpu_deadlock.py             # may hang under jax 0.10
    python benchmarks/xla_cpu_deadlock.py --one-core  # finishes under jax 0.10

(Under jaxlib 0.9 one thread is no way out: its batched SVD blocks on the pool even
when the pool is its own thread alone; the test suite set up that way hung there.)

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


def run(one_core: bool, timeout: float) -> bool:
    tests = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests")
    pin = (lambda: os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})) if one_core else None
    try:
        out = subprocess.run([sys.executable, "-c", CHILD.format(tests=tests)],
                             capture_output=True, text=True, timeout=timeout, preexec_fn=pin)
    except subprocess.TimeoutExpired:
        return False
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return "finished" in out.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--one-core", action="store_true",
                    help="run the program on one core (XLA's thread pool then has one thread)")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds (default 60)")
    args = ap.parse_args()
    ok = run(args.one_core, args.timeout)
    print("finished" if ok else f"hung (no result within {args.timeout:g} s)")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
