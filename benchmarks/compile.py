"""Compile-time benchmark (issue 33): cold compile seconds of the 14-trial prediction
(b), its Jacobian (g, forward mode: 11 tangents, 13 columns) and the gradient of a
scalar loss (d), each in a fresh process with no compilation cache, for each
estimator strategy (``FAST``, ``LEAN``), with the warm run time of each program.
14 trials x 120 s at Ts = 0.01 (``forward.py``'s forcing and set-up), Table 5
parameters.

    python benchmarks/compile.py [--quick] [--programs b,g,d] [--strategies fast,lean]

A strategy is ``fast``, ``lean`` or ``cNrMlK``: N core registers, M response
registers, a short lag line of K slots (0: none), e.g. ``c8r1l0``.

Writes benchmarks/results/compile.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, sys.argv[4])
from forward import experiment  # its set-up: configure_cpu, the benchmark's forcing
import jaxdriver as jd
program, strategy, duration = sys.argv[1], sys.argv[2], float(sys.argv[3])
exp = experiment(duration, 0.01)
trials, n = exp.trials, round(duration / 0.01)
from jaxdriver.cli import STRATEGIES
if strategy in STRATEGIES:
    chosen = STRATEGIES[strategy]
else:  # "c8r1l0": 8 core registers, 1 response register, no short lag line ("l8": one of 8)
    import re
    c, r, l = re.fullmatch(r"c(\d+)r(\d+)l(\d+)", strategy).groups()
    chosen = jd.Strategy(int(c), int(r), (int(l),) if int(l) else ())
prepared = jd.prepare(exp, strategy=chosen)
params = jd.simulate.params_by_vehicle(jd.TABLE5, prepared.vehicles)
if program == "b":
    fn = lambda: jd.predict_experiment(params, prepared)
elif program == "g":
    fn = lambda: jd.prediction_jacobian(params, prepared)
else:
    w = {k: jnp.asarray(np.random.default_rng(1).normal(size=n)) for k in trials}
    loss = lambda q: sum(jnp.mean(w[k] * p.delta) for k, p in
                         jd.predict_experiment(q, prepared).items())
    g = jax.jit(jax.grad(loss))
    fn = lambda: g(params)
t0 = time.perf_counter(); jax.block_until_ready(fn()); first = time.perf_counter() - t0
runs = []
for _ in range(3):
    t0 = time.perf_counter(); jax.block_until_ready(fn()); runs.append(time.perf_counter() - t0)
print(json.dumps({"first_call_s": first, "run_s": min(runs), "compile_s": first - min(runs)}))
"""


def measure(program: str, strategy: str, duration: float) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, program, strategy, str(duration),
                          str(ROOT / "benchmarks")], capture_output=True, text=True,
                         check=True, env={**os.environ, "JAX_COMPILATION_CACHE_DIR": ""})
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="20 s trials")
    ap.add_argument("--programs", default="b,g,d")
    ap.add_argument("--strategies", default="lean,fast")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/compile.json")
    args = ap.parse_args()
    duration = 20.0 if args.quick else 120.0
    import jax

    # A run of some programs updates their entries and keeps the others' (each entry
    # carries its own date and jax version).
    result = json.loads(args.out.read_text()) if args.out.exists() else {}
    config = {"Ts": 0.01, "duration_s": duration, "trials": 14,
              "machine": platform.processor() or platform.machine()}
    if result.get("config", config) != config:
        result = {}  # another set-up: start afresh
    result["config"] = config
    names = {"b": "prediction", "g": "jacobian", "d": "gradient"}
    for strategy in args.strategies.split(","):
        for program in args.programs.split(","):
            r = measure(program, strategy, duration)
            r.update(jax=jax.__version__, date=time.strftime("%Y-%m-%d"))
            result[f"{program}_{names[program]}_{strategy}"] = r
            print(f"({program}) {names[program]:10s} {strategy:4s}: compile "
                  f"{r['compile_s']:6.1f} s, run {r['run_s']:.3f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
