"""Recovery benchmark (issue 35): the whole procedure over several noise realisations of
two synthetic drivers, in one process (the programs compile once: every realisation has
the same shapes).

For each driver and seed: ``generate_experiment`` (14 trials x 120 s, ``Ts = 0.01``,
driver noise, forcing and noise from the seed), a Box-Jenkins fit of every trial, and
``identify_driver`` (steps 1-4; the separate sets only for the seeds in
``--separate-seeds``, they cost 1.5-3x the single set). Per parameter it reports the median
error against the truth (relative for scales, in seconds for delays and times), the
spread over the realisations (sample standard deviation) beside the median standard
error the refinement reports, and the single (and separate) sets' VAF as a fraction of
the Box-Jenkins bound on both windows (the mean over trials of the per-trial ratio).
Only parameters that some step freed are summarised.

``--mirrored-seeds`` also runs those seeds with their driver noise negated (the model
is linear, so that steering is ``2 delta_clean - delta``; Gaussian noise makes ``e``
and ``-e`` equally likely). Each pair's mean error cancels the noise's first-order
term, so the mean over pairs estimates the estimator's bias with far less spread than
independent realisations do (``antithetic`` in the results, beside the summary of each
pair, both signs counted, as ``summary_pairs``).

    python benchmarks/recovery.py [--drivers 2,4] [--seeds 0,1,2,3,4]
                                  [--mirrored-seeds 0,1,2,3,4]
                                  [--separate-seeds 0] [--population 16]
                                  [--generations 40] [--Ts 0.01] [--duration 120]
                                  [--trials A1,...] [--work DIR] [--out FILE]

Each realisation's result is kept under ``--work`` (default
``benchmarks/results/recovery_runs/``, not committed) with its settings, and reused by
a rerun with the same settings, so an interrupted benchmark continues. Writes
``benchmarks/results/recovery.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DELAYS = ("tau_vi", "tau_ve", "T_t", "T_p")  # errors in seconds; the rest relative


def in_seconds(label: str) -> bool:
    return label.split(" ")[0] in DELAYS


def error(label: str, found, true):
    """Error against the truth: in seconds for a delay or time, else relative."""
    return found - true if in_seconds(label) else (found - true) / true


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def vaf_ratios(vaf: dict) -> dict[str, float]:
    """Mean over trials of each set's VAF over the bound's, per window."""
    out = {}
    for label in ("single", "separate"):
        for window in ("vaf_id", "vaf_val"):
            r = [e[label][window] / e["box_jenkins"][window] for e in vaf.values()
                 if label in e and e["box_jenkins"].get(window)]
            if r:
                out[f"{label} {window[4:]}"] = float(np.mean(r))
    return out


def mirrored(noisy, clean):
    """The experiment ``noisy`` with its driver noise negated: ``2 clean - noisy`` (the
    model is linear, so this is the steering the opposite noise draw gives)."""
    out = copy.deepcopy(noisy)
    for name, t in out.trials.items():
        t.delta = 2.0 * clean.trials[name].delta - noisy.trials[name].delta
    return out


def one_realisation(driver: int, seed: int, separate: bool, options, *, Ts=0.01,
                    duration=120.0, trials=None, mirror=False) -> dict:
    import jax

    from jaxdriver.cli import _fit_bj, _vaf_table
    from jaxdriver.experiment import SYNTHETIC_DRIVERS, TABLE5
    from jaxdriver.procedure import identify_driver
    from jaxdriver.report import parameter_rows, standard_errors
    from jaxdriver.simulate import generate_experiment

    truth = SYNTHETIC_DRIVERS[driver - 1]
    t0 = time.perf_counter()
    exp = generate_experiment(truth, trials=trials, seed=seed, duration=duration, Ts=Ts)
    if mirror:
        exp = mirrored(exp, generate_experiment(truth, trials=trials, seed=seed,
                                                duration=duration, Ts=Ts, noise=False))
    t_gen = time.perf_counter() - t0
    models, _, _ = _fit_bj(exp, f"driver{driver} seed {seed}")
    t_bj = time.perf_counter() - t0 - t_gen
    result, preds = identify_driver(
        exp, models, TABLE5, key=jax.random.PRNGKey(seed), options=options,
        separate=separate, log=lambda msg: print(f"  [{driver}/{seed}] {msg}", flush=True))
    vaf = _vaf_table(exp, preds["single"], preds["separate"], models)
    return {"driver": driver, "seed": seed, "mirror": mirror,
            "truth": dict(parameter_rows(truth)),
            "found": dict(parameter_rows(result["params"])),
            "standard_errors": standard_errors(result),
            "noise_ratio": result["noise_ratio"], "vaf": vaf, "vaf_ratio": vaf_ratios(vaf),
            "seconds": {"generate": t_gen, "box_jenkins": t_bj,
                        "steps": {k: s["seconds"] for k, s in result["steps"].items()},
                        "separate": sum(s["record"]["seconds"]
                                        for s in result["separate"].values())}}


def summarise(runs: list[dict]) -> dict:
    """Per driver and label: truth, median error, spread and median standard error."""
    out = {}
    for driver in sorted({r["driver"] for r in runs}):
        rs = [r for r in runs if r["driver"] == driver]
        rows = {}
        freed = set.intersection(*(set(r["standard_errors"]) for r in rs))
        for label, true in rs[0]["truth"].items():
            if label not in freed:
                continue
            found = np.array([r["found"][label] for r in rs])
            se = [r["standard_errors"][label] for r in rs]
            seconds = in_seconds(label)
            err = error(label, found, true)
            rows[label] = {
                "true": true, "found_median": float(np.median(found)),
                ("median_error_s" if seconds else "median_relative_error"):
                    float(np.median(err)),
                ("median_abs_error_s" if seconds else "median_abs_relative_error"):
                    float(np.median(np.abs(err))),
                "spread": float(np.std(found, ddof=1)) if len(rs) > 1 else None,
                "median_standard_error": float(np.median(se))}
        ratios = {k: float(np.mean([r["vaf_ratio"][k] for r in rs if k in r["vaf_ratio"]]))
                  for k in {k for r in rs for k in r["vaf_ratio"]}}
        out[f"driver{driver}"] = {"realisations": len(rs), "parameters": rows,
                                  "vaf_ratio": ratios,
                                  "noise_ratio": [r["noise_ratio"] for r in rs]}
    return out


def antithetic(runs: list[dict]) -> dict:
    """Per driver and label, from the seeds run with both signs of their noise: the
    mean over seeds of ``(err(e) + err(-e)) / 2`` and its standard error. The driver
    noise is Gaussian, so ``e`` and ``-e`` are equally likely and this mean estimates
    the estimator's bias without the noise's first-order term, which the pair cancels."""
    out = {}
    for driver in sorted({r["driver"] for r in runs}):
        by_seed = {}
        for r in runs:
            if r["driver"] == driver:
                by_seed.setdefault(r["seed"], {})[bool(r.get("mirror"))] = r
        pairs = [p for p in by_seed.values() if len(p) == 2]
        if not pairs:
            continue
        rows = {}
        for label, true in pairs[0][False]["truth"].items():
            if label not in pairs[0][False]["standard_errors"]:
                continue
            err = np.array([[error(label, p[m]["found"][label], true) for m in (False, True)]
                            for p in pairs])
            mean = err.mean(axis=1)
            rows[label] = {"bias": float(mean.mean()), "pairs": len(pairs),
                           "standard_error": float(mean.std(ddof=1) / np.sqrt(len(pairs)))
                           if len(pairs) > 1 else None,
                           "unit": "s" if in_seconds(label) else "relative"}
        out[f"driver{driver}"] = rows
    return out


def markdown(summary: dict) -> str:
    """The summary as a markdown table: per parameter and driver the truth, the median
    error, the spread over the realisations against the median standard error."""
    drivers = list(summary)
    head = "| parameter | " + " | ".join(
        f"{d}: true, median error, spread / s.e." for d in drivers) + " |"
    lines = [head, "|---|" + "---:|" * len(drivers)]
    for label in summary[drivers[0]]["parameters"]:
        cells = []
        for d in drivers:
            r = summary[d]["parameters"][label]
            if "median_error_s" in r:
                err = f"{r['median_error_s']:+.3f} s"
            else:
                err = f"{100 * r['median_relative_error']:+.1f} %"
            se = r["median_standard_error"]
            ratio = "" if not se or r["spread"] is None else f"{r['spread']:.3g} / {se:.3g}"
            cells.append(f"{r['true']:g}, {err}, {ratio}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drivers", type=_ints, default=[2, 4])
    ap.add_argument("--seeds", type=_ints, default=[0, 1, 2, 3, 4])
    ap.add_argument("--separate-seeds", type=_ints, default=[0])
    ap.add_argument("--mirrored-seeds", type=_ints, default=[],
                    help="seeds also run with their driver noise negated")
    ap.add_argument("--population", type=int, default=16)
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--Ts", type=float, default=0.01)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--trials", default=None, help="comma-separated (default all 14)")
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks/results/recovery_runs")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/recovery.json")
    args = ap.parse_args()
    import jax

    import jaxdriver
    from jaxdriver.procedure import Options

    jaxdriver.configure_cpu()
    options = Options(population=args.population, generations=args.generations)
    trials = None if args.trials is None else args.trials.split(",")
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    runs = []
    cases = [(s, False) for s in args.seeds] + [(s, True) for s in args.mirrored_seeds]
    for driver in args.drivers:
        for seed, mirror in cases:
            settings = {"Ts": args.Ts, "duration": args.duration, "trials": trials,
                        "population": args.population, "generations": args.generations,
                        "separate": seed in args.separate_seeds and not mirror}
            name = f"driver{driver}_seed{seed}" + ("_mirror" if mirror else "")
            path = args.work / f"{name}.json"
            if path.exists():
                saved = json.loads(path.read_text())
                if saved.get("settings") == settings:
                    runs.append(saved)
                    continue
            print(f"{name} ({time.perf_counter() - t0:.0f} s)", flush=True)
            run = one_realisation(driver, seed, settings["separate"], options,
                                  Ts=args.Ts, duration=args.duration, trials=trials,
                                  mirror=mirror)
            run["settings"] = settings
            path.write_text(json.dumps(run, indent=1))
            runs.append(run)
    result = {"config": {"drivers": args.drivers, "seeds": args.seeds,
                         "separate_seeds": args.separate_seeds,
                         "population": args.population, "generations": args.generations,
                         "Ts": args.Ts, "duration": args.duration, "trials": trials,
                         "machine": platform.processor() or platform.machine(),
                         "jax": jax.__version__, "date": time.strftime("%Y-%m-%d")},
              "summary": summarise([r for r in runs if not r.get("mirror")]), "runs": runs}
    if args.mirrored_seeds:
        result["config"]["mirrored_seeds"] = args.mirrored_seeds
        paired = {(r["driver"], r["seed"]) for r in runs if r.get("mirror")}
        result["summary_pairs"] = summarise([r for r in runs
                                             if (r["driver"], r["seed"]) in paired])
        result["antithetic"] = antithetic(runs)
    args.out.write_text(json.dumps(result, indent=1))
    print(markdown(result["summary"]))
    if args.mirrored_seeds:
        print("over the mirrored seeds, both signs of their noise:")
        print(markdown(result["summary_pairs"]))
        print("bias from the antithetic pairs (mean of (err(e) + err(-e)) / 2, its s.e.):")
        for d, rows in result["antithetic"].items():
            print(d, {k: f"{v['bias']:+.4f} +- {v['standard_error'] or float('nan'):.4f}"
                      for k, v in rows.items()})
    for d, r in result["summary"].items():
        print(d, "VAF / bound:", {k: round(v, 3) for k, v in sorted(r["vaf_ratio"].items())},
              "noise ratio:", [round(x, 3) for x in r["noise_ratio"]])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
