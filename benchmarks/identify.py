"""Identification benchmark (issue 35): wall time of ``jaxdriver identify`` for one
synthetic driver in a fresh process, cold (a new compilation-cache folder) and warm
(the same command again, its programs loaded from that folder), with the seconds per
step and the recovery of the true parameters; and the re-identification, warm
(``--start`` within 20 % of the truth, ``--refine-only``).

    python benchmarks/identify.py [--driver 2] [--duration 120] [--trials A1,...]
                                  [--population 16] [--generations 40] [--seed 0]
                                  [--paper-budget]

Writes benchmarks/results/identify.json. The experiment is ``jaxdriver generate
--driver N`` (driver noise on) at Ts = 0.01.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(args, env) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxdriver.cli", *map(str, args)], check=True,
                   env=env, cwd=ROOT)
    return time.perf_counter() - t0


def relative_errors(found: dict, truth: dict, vehicles) -> dict:
    """Per parameter (and vehicle): relative error, or absolute for delays and times."""
    out = {}
    for name, value in truth.items():
        for v in vehicles:
            t = value[v] if isinstance(value, dict) else value
            f = found[name][v] if isinstance(found[name], dict) else found[name]
            key = f"{name} ({v})" if isinstance(value, dict) else name
            if key in out:
                continue
            absolute = name in ("tau_vi", "tau_ve", "T_t", "T_p")
            out[key] = {"true": t, "found": f,
                        "error_s" if absolute else "relative_error":
                            (f - t) if absolute else (f - t) / t}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--driver", type=int, default=2)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--trials", default=None)
    ap.add_argument("--population", type=int, default=16)
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/identify.json")
    ap.add_argument("--paper-budget", action="store_true",
                    help="only the same identification with the paper's GA budget "
                         "(population 100, 100 generations), added to --out beside the "
                         "default run's entries, which it keeps")
    args = ap.parse_args()
    import jax

    from jaxdriver.experiment import SYNTHETIC_DRIVERS

    truth = SYNTHETIC_DRIVERS[args.driver - 1]
    work = Path(tempfile.mkdtemp(prefix="jaxdriver-identify-"))
    env = {**os.environ, "JAXDRIVER_CACHE_DIR": str(work / "cache")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    exp = work / f"driver{args.driver}"
    gen = ["generate", exp, "--driver", args.driver, "--seed", args.seed,
           "--duration", args.duration]
    if args.trials:
        gen += ["--trials", args.trials]
    run(gen, {**env, "JAXDRIVER_CACHE_DIR": ""})
    run(["bj", exp, "--out", work / "bj"], env)
    ident = ["identify", exp, "--bj", work / "bj", "--population", args.population,
             "--generations", args.generations, "--seed", args.seed]
    config = {**vars(args), "out": str(args.out), "Ts": 0.01,
              "machine": platform.processor() or platform.machine(),
              "cpus": os.cpu_count(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d")}
    vehicles = ("fast", "slow")
    if args.paper_budget:
        result = json.loads(args.out.read_text())
        ident[ident.index("--population") + 1] = 100
        ident[ident.index("--generations") + 1] = 100
        out = work / "id_paper"
        seconds = run(ident + ["--out", out], env)
        res = json.loads((out / exp.name / "results.json").read_text())
        result["paper_budget"] = {
            "config": {**config, "population": 100, "generations": 100}, "wall_s": seconds,
            "steps": {k: {"seconds": s["seconds"], "cost": s["cost"]}
                      for k, s in res["steps"].items()},
            "default_steps": {k: {"seconds": s["seconds"], "cost": s["cost"]}
                              for k, s in result["cold"]["steps"].items()},
            "recovery": relative_errors(res["params"], truth, vehicles), "vaf": res["vaf"]}
        args.out.write_text(json.dumps(result, indent=1))
        paper = result["paper_budget"]
        for k, s in paper["steps"].items():
            print(f"step {k}: cost {s['cost']:.4e} (default budget "
                  f"{paper['default_steps'][k]['cost']:.4e})")
        print(f"wrote {args.out}")
        return
    result = {"config": config}
    # cold: a fresh cache folder (everything compiles); warm: the same command again,
    # the programs loaded from that folder (tracing and lowering still run).
    for label in ("cold", "warm"):
        out = work / f"id_{label}"
        seconds = run(ident + ["--out", out], env)
        res = json.loads((out / exp.name / "results.json").read_text())
        result[label] = {"wall_s": seconds,
                         "steps": {k: {"seconds": s["seconds"], "cost": s["cost"],
                                       "refinement": s["refinement"],
                                       "search": s.get("search")}
                                   for k, s in res["steps"].items()},
                         "separate_s": sum(s["seconds"] for s in res["separate"].values()),
                         "params": res["params"]}
        print(f"{label}: {seconds:.0f} s", flush=True)
    result["warm_equals_cold"] = result["warm"]["params"] == result["cold"]["params"]
    result["recovery"] = relative_errors(res["params"], truth, vehicles)
    result["vaf"] = res["vaf"]
    result["noise_ratio"] = res["noise_ratio"]
    # Re-identification: a start within 20 % of the truth, gradients alone.
    start = {k: ({v: x * (1.2 if i % 2 else 0.85) for v, x in val.items()}
                 if isinstance(val, dict) else val * (1.2 if i % 2 else 0.85))
             for i, (k, val) in enumerate(truth.items())}
    (work / "start.json").write_text(json.dumps(start))
    seconds = run(ident + ["--out", work / "re", "--start", work / "start.json",
                           "--refine-only"], env)
    res = json.loads((work / "re" / exp.name / "results.json").read_text())
    result["reidentify_warm"] = {
        "wall_s": seconds, "single_set_s": sum(s["seconds"] for s in res["steps"].values()),
        "separate_s": sum(s["seconds"] for s in res["separate"].values()),
        "recovery": relative_errors(res["params"], truth, vehicles)}
    print(f"re-identification (refine only, warm): {seconds:.0f} s, single set "
          f"{result['reidentify_warm']['single_set_s']:.0f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
