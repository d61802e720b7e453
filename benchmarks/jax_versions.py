"""Benchmark: the population prediction (forward.py's (c)) under two jax installations,
side by side in one run.

Each interpreter given (a Python with jax, jaxlib and jaxdriver's dependencies; the
package is taken from this checkout) runs, in a child process of its own, after
``jaxdriver.configure_cpu()``: the 14-trial, 120 s prediction at ``Ts = 0.01`` of a
population (forward.py's forcing and population), first call (compile and run) and
the best of three further runs per member; the children alternate, so the machine's
drift moves both alike. The predictions of the interpreters are compared.

    python benchmarks/jax_versions.py PYTHON_A PYTHON_B [--population 16] [--rounds 2]

Writes benchmarks/results/jax_versions.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
from forward import experiment, population  # configure_cpu, the benchmark's set-up
import jax, numpy as np
import jaxdriver as jd
size, out = int(sys.argv[2]), sys.argv[3]
prepared = jd.prepare(experiment(120.0, 0.01))
pop = population(size)
t0 = time.perf_counter(); pred = jax.block_until_ready(jd.predict_population(pop, prepared))
first = time.perf_counter() - t0
runs = []
for _ in range(3):
    t0 = time.perf_counter(); jax.block_until_ready(jd.predict_population(pop, prepared))
    runs.append(time.perf_counter() - t0)
np.savez(out, **{k: np.asarray(p.delta) for k, p in pred.items()})
print(json.dumps({"jax": jax.__version__, "devices": jax.device_count(),
                  "first_call_s": first, "per_member_s": min(runs) / size,
                  "runs_s": runs}))
"""


def measure(python: str, size: int, out: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_COMPILATION_CACHE_DIR": ""}
    run = subprocess.run([python, "-c", CHILD, str(ROOT / "benchmarks"), str(size), out],
                         capture_output=True, text=True, env=env, check=False)
    if run.returncode:
        sys.exit(f"{python}: the child failed:\n{run.stderr[-3000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pythons", nargs=2, help="two Python interpreters, each with its jax")
    ap.add_argument("--population", type=int, default=16, help="members (default 16)")
    ap.add_argument("--rounds", type=int, default=2,
                    help="alternated runs of each interpreter (default 2)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/jax_versions.json")
    args = ap.parse_args()
    results = {p: [] for p in args.pythons}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for i, python in enumerate(args.pythons):
                res = measure(python, args.population, f"{tmp}/{i}.npz")
                results[python].append(res)
                print(f"round {r}: jax {res['jax']} ({res['devices']} devices): first call "
                      f"{res['first_call_s']:.1f} s, {res['per_member_s']:.4f} s a member",
                      flush=True)
        a, b = (np.load(f"{tmp}/{i}.npz") for i in range(2))
        diff = max(float(np.abs(a[k] - b[k]).max() / np.abs(b[k]).max()) for k in a.files)
    summary = {p: {"jax": runs[0]["jax"],
                   "per_member_s": min(x["per_member_s"] for x in runs),
                   "first_call_s": [x["first_call_s"] for x in runs]}
               for p, runs in results.items()}
    sa, sb = summary.values()
    out = {"date": time.strftime("%Y-%m-%d"), "population": args.population,
           "trials": 14, "duration_s": 120.0, "Ts": 0.01, "runs": results,
           "summary": summary, "ratio_per_member_a_over_b":
           sa["per_member_s"] / sb["per_member_s"], "max_rel_diff_a_b": diff}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"jax {sa['jax']} / jax {sb['jax']} per member: "
          f"{out['ratio_per_member_a_over_b']:.3f}; predictions differ by {diff:.1e} "
          f"(relative); wrote {args.out}")


if __name__ == "__main__":
    main()
