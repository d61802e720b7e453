"""jaxdriver: predict how a human driver steers, from Nash & Cole's driver model with
sensory dynamics (optimal control and Kalman filtering through vision, canals and
otoliths), in JAX.

    jaxdriver demo [--out DIR] [--quick] [--resume]   the built-in study, figures, report
    jaxdriver generate OUT_DIR [--params P.json] [--trials A1,A7] [--seed N]
                       [--noise-seed N] [--duration 120] [--Ts 0.01] [--noise/--no-noise]
    jaxdriver simulate EXP_DIR --params P.json --out OUT_DIR [--Ts TS]
    jaxdriver bj EXP_DIR --out OUT_DIR
    jaxdriver identify EXP_DIR [EXP_DIR ...] --out OUT_DIR [--resume] ...
    jaxdriver report RESULTS_DIR [--out DIR]

Bad input gives one line naming the file and the problem, exit status 2.

Compiled programs are kept on disk between runs (``compilation_cache_dir``), so a
command run again on data of the same shape skips most of its compile time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from jaxdriver import io
from jaxdriver.experiment import SYNTHETIC_DRIVERS, TABLE5, TS_DEFAULT, Experiment
from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW, vaf, window_mask
from jaxdriver.plant import FAST, LEAN

EXIT_INPUT = 2
STRATEGIES = {"fast": FAST, "lean": LEAN}
CACHE_ENV = "JAXDRIVER_CACHE_DIR"


def compilation_cache_dir(env=os.environ) -> Path | None:
    """Where the command keeps compiled programs: ``$JAXDRIVER_CACHE_DIR`` (empty: no
    cache), else ``$XDG_CACHE_HOME/jaxdriver`` or ``~/.cache/jaxdriver``. None as well
    where the user configures JAX's own cache (``JAX_COMPILATION_CACHE_DIR``), which JAX
    then applies (README, Known limitations: what it saves)."""
    if "JAX_COMPILATION_CACHE_DIR" in env:
        return None
    if CACHE_ENV in env:
        return Path(env[CACHE_ENV]).expanduser() if env[CACHE_ENV] else None
    base = env.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "jaxdriver"


def _enable_compilation_cache() -> None:
    path = compilation_cache_dir()
    if path is not None:
        import jax

        # JAX's default keeps programs that took >= 1 s to compile: the few large ones
        # (~11 MB for three trials). No size cap: JAX's needs the filelock package.
        jax.config.update("jax_compilation_cache_dir", str(path))


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _params(path, driver: int | None = None) -> dict:
    if path is not None and driver is not None:
        raise io.InputError(f"{path}: give --params or --driver, not both")
    if driver is not None:
        return SYNTHETIC_DRIVERS[driver - 1]
    return TABLE5 if path is None else io.load_params(path)


def _at_least(minimum: int):
    def parse(text: str) -> int:
        n = int(text)
        if n < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text}")
        return n
    return parse


def _driver(text: str) -> int:
    n = int(text)
    if not 1 <= n <= len(SYNTHETIC_DRIVERS):
        raise argparse.ArgumentTypeError(f"must be 1..{len(SYNTHETIC_DRIVERS)}, got {text}")
    return n


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def cmd_generate(args) -> None:
    from jaxdriver.simulate import generate_experiment

    table = _params(args.params, getattr(args, "driver", None))
    trials = None if args.trials is None else [t.strip() for t in args.trials.split(",") if t]
    _log(f"generating {len(trials or range(14))} trial(s), {args.duration:g} s at Ts={args.Ts:g}"
         f" ({'with' if args.noise else 'without'} driver noise) ...")
    t0 = time.perf_counter()
    exp = generate_experiment(table, trials=trials, seed=args.seed, duration=args.duration,
                              Ts=args.Ts, noise=args.noise, noise_seed=args.noise_seed)
    io.write_files(args.out_dir, io.experiment_files(exp))
    _log(f"wrote {args.out_dir} ({time.perf_counter() - t0:.1f} s)")


def _decimate(exp: Experiment, Ts: float | None, path) -> Experiment:
    if Ts is None:
        return exp
    try:
        return exp.decimated(Ts)
    except ValueError as e:
        raise io.InputError(f"{path}: --Ts: {e}") from None


def _vaf_summary(t, measured, simulated) -> dict:
    out = {"vaf": vaf(measured, simulated)}
    for key, window in (("vaf_id", ID_WINDOW), ("vaf_val", VAL_WINDOW)):
        mask = window_mask(t, window)
        if t[-1] >= window[1] - 1e-9 and np.any(measured[mask] != 0):
            out[key] = vaf(measured[mask], simulated[mask])
    return out


def cmd_simulate(args) -> None:
    from jaxdriver.simulate import predict_table

    exp = _decimate(io.load_experiment(args.exp_dir), args.Ts, args.exp_dir)
    table = io.load_params(args.params)
    io.check_params_cover(args.params, table, {t.spec.vehicle_name for t in exp.trials.values()})
    _log(f"simulating {len(exp.trials)} trial(s) at Ts={exp.Ts:g} ...")
    t0 = time.perf_counter()
    preds = predict_table(table, exp)
    files, summary = {}, {"Ts": exp.Ts, "params": str(args.params), "trials": {}}
    for name, trial in exp.trials.items():
        pred = preds[name]
        if not bool(pred.ok):
            raise io.InputError(f"{args.params}: trial {name}: the driver model has no "
                                "stabilising Riccati solution for these parameters")
        t = exp.time(name)
        d = np.asarray(pred.delta)
        files[f"{name}.csv"] = io.csv_text({"t": t, "delta_sim": d})
        entry = {"ok": True}
        if trial.delta is not None and np.any(trial.delta != 0):
            entry.update(_vaf_summary(t, trial.delta, d))
        summary["trials"][name] = entry
    files["summary.json"] = io.json_text(summary)
    io.write_files(args.out, files)
    _log(f"wrote {args.out} ({time.perf_counter() - t0:.1f} s)")
    for name, e in summary["trials"].items():
        if "vaf" in e:
            print(f"{name:>4}  VAF {e['vaf']:6.2f} %")


def _fit_bj(exp: Experiment, exp_dir) -> tuple[dict, dict, dict]:
    """Box-Jenkins fit of each trial: ``(models, files, summary)``, ``files`` those of
    a ``bj`` output (``<trial>.json`` and ``summary.json``)."""
    from jaxdriver.boxjenkins import fit_trial, trial_delay_ranges

    models, files, summary = {}, {}, {"Ts": exp.Ts, "trials": {}}
    for name, trial in exp.trials.items():
        if trial.delta is None:
            raise io.InputError(f"{exp_dir}: trial {name} has no measured 'delta' column")
        _log(f"Box-Jenkins {name} ...")
        forcing = {"f_t": trial.f_t, "f_v": trial.f_v, "f_w": trial.f_w}
        try:
            model, entry = fit_trial(exp.time(name), trial.delta, forcing,
                                     nk_range=trial_delay_ranges(exp.Ts, trial.spec.uses_preview))
        except ValueError as e:
            raise io.InputError(f"{exp_dir}: trial {name}: {e}") from None
        models[name] = model
        files[f"{name}.json"] = io.json_text(model.to_dict())
        summary["trials"][name] = entry
    files["summary.json"] = io.json_text(summary)
    return models, files, summary


def cmd_bj(args) -> None:
    exp = io.load_experiment(args.exp_dir)
    _, files, summary = _fit_bj(exp, args.exp_dir)
    io.write_files(args.out, files)
    for name, e in summary["trials"].items():
        val = "   n/a" if e.get("vaf_val") is None else f"{e['vaf_val']:6.2f}"
        print(f"{name:>4}  VAF id {e['vaf_id']:6.2f} %  val {val} %")


def _noise_models(exp: Experiment, exp_dir, bj_dir, out_dir) -> dict:
    """Each trial's Box-Jenkins model: read from ``bj_dir`` (a ``jaxdriver bj``
    output) or fitted now and written under ``out_dir / "boxjenkins"``."""
    from jaxdriver.boxjenkins import BoxJenkinsModel

    if bj_dir is None:
        models, files, _ = _fit_bj(exp, exp_dir)
        io.write_files(Path(out_dir) / "boxjenkins", files)
        return models
    models = {}
    for name in exp.trials:
        path = Path(bj_dir) / f"{name}.json"
        try:
            models[name] = BoxJenkinsModel.from_dict(io.read_json(path))
        except (ValueError, TypeError, KeyError) as e:
            raise io.InputError(f"{path}: not a Box-Jenkins model ({e})") from None
    return models


def _check_identifiable(exp: Experiment, path) -> None:
    from jaxdriver.procedure import PAPER_STEPS

    for name, trial in exp.trials.items():
        if trial.delta is None or not np.any(trial.delta):
            raise io.InputError(f"{path}: trial {name} has no measured 'delta' column")
    # A step without any of its trials is skipped (a lab may run some conditions only),
    # but the procedure needs some trial to fit.
    known = {n for step in PAPER_STEPS for n in step.trials}
    if not known & set(exp.trials):
        raise io.InputError(f"{path}: the identification steps fit trials A1..A14; the "
                            f"experiment has none of them")
    if exp.Ts * exp.trials[next(iter(exp.trials))].n_samples < ID_WINDOW[1] - 1e-9:
        raise io.InputError(f"{path}: trials must cover the identification window "
                            f"{ID_WINDOW[0]:g}-{ID_WINDOW[1]:g} s")


def _vaf_table(exp: Experiment, single: dict, separate: dict, bj_models: dict) -> dict:
    """Per trial the VAF (eq. 14) on both windows of Box-Jenkins, separate and single
    sets (Fig. 7, Table 4)."""
    out = {}
    for name, trial in exp.trials.items():
        t = exp.time(name)
        U = np.stack([trial.f_t, trial.f_v, trial.f_w], axis=1)
        m = bj_models[name]
        inputs = [i for i, x in enumerate((trial.f_t, trial.f_v, trial.f_w)) if np.any(x)]
        bj_sim = m.simulate(U[:, inputs])
        out[name] = {}
        for label, sim in (("box_jenkins", bj_sim), ("separate", separate.get(name)),
                           ("single", None if single is None else single.get(name))):
            if sim is not None:
                out[name][label] = _vaf_summary(t, trial.delta, np.asarray(sim))
    return out


def _prediction_arrays(exp: Experiment, preds: dict) -> dict:
    """Per trial ``<trial>_<column>``: its time, forcing and measured steering and the
    single and separate sets' predictions, for `jaxdriver report`."""
    out = {}
    for name, trial in exp.trials.items():
        cols = {"t": exp.time(name), "f_t": trial.f_t, "f_v": trial.f_v, "f_w": trial.f_w,
                "delta": trial.delta, "separate": preds["separate"].get(name)}
        if preds["single"] is not None:
            cols["single"] = preds["single"][name]
        out.update({f"{name}_{k}": np.asarray(v) for k, v in cols.items() if v is not None})
    return out


def _averaged(exps: dict) -> Experiment:
    """The drivers' measured steering averaged trial by trial, over the trials all
    experiments share; their forcing must be the same (the paper's drivers drove the
    same forcing signals)."""
    from jaxdriver.experiment import TrialData

    (first_dir, first), *others = exps.values()
    names = [n for n in first.trials if all(n in e.trials for _, e in others)]
    if not names:
        raise io.InputError(f"{first_dir}: averaged data: the experiments share no trial")
    trials = {}
    for n in names:
        t0 = first.trials[n]
        for d, e in others:
            t = e.trials[n]
            if (e.Ts != first.Ts or t.n_samples != t0.n_samples
                    or not all(np.allclose(getattr(t, k), getattr(t0, k), rtol=1e-9, atol=1e-12)
                               for k in ("f_t", "f_v", "f_w"))):
                raise io.InputError(f"{d}: averaged data: trial {n} has other forcing, sample "
                                    f"time or length than in {first_dir}")
        delta = np.mean([e.trials[n].delta for _, e in exps.values()], axis=0)
        trials[n] = TrialData(t0.spec, t0.f_t, t0.f_v, t0.f_w, t0.f_v_dot, delta)
    return Experiment(first.Ts, trials)


def _identify_one(driver: str, exp: Experiment, exp_dir, bj_dir, args, start, options, *,
                  fixed_W=None, single=False) -> dict:
    import jax

    from jaxdriver.procedure import identify_driver
    from jaxdriver.report import PREDICTIONS_FILE

    out = Path(args.out)
    ddir = out / driver
    if args.resume and (ddir / "results.json").exists() and (ddir / PREDICTIONS_FILE).exists():
        _log(f"[{driver}] identification finished before, reused")
        if single:
            io.write_files(out, {"params.json": (ddir / "params.json").read_text()})
        return io.read_json(ddir / "results.json")
    t0 = time.perf_counter()
    models = _noise_models(exp, exp_dir, bj_dir, ddir)
    result, preds = identify_driver(
        exp, models, start, key=jax.random.PRNGKey(args.seed), options=options,
        fixed_W=fixed_W, checkpoint_dir=ddir / "checkpoint",
        log=lambda msg: _log(f"[{driver} {time.perf_counter() - t0:6.0f} s] {msg}"))
    result["vaf"] = _vaf_table(exp, preds["single"], preds["separate"], models)
    result["separate"] = {n: {"params": r["params"], **r["record"]}
                          for n, r in result["separate"].items()}
    result["box_jenkins"] = {n: m.to_dict() for n, m in models.items()}
    if fixed_W is not None:
        result["W_fixed"] = fixed_W
    files = {"params.json": io.json_text(result["params"]),
             "results.json": io.json_text(result)}
    io.write_npz(ddir / PREDICTIONS_FILE, _prediction_arrays(exp, preds))
    io.write_files(ddir, files)
    if single:
        io.write_files(out, {"params.json": files["params.json"]})
    _log(f"wrote {ddir} ({time.perf_counter() - t0:.0f} s)")
    for name, e in result["vaf"].items():
        cells = "  ".join(f"{k} {e[k].get('vaf_id', float('nan')):6.2f}/"
                          f"{e[k].get('vaf_val', float('nan')):6.2f}"
                          for k in ("box_jenkins", "separate", "single") if k in e)
        print(f"{driver} {name:>4}  VAF id/val %  {cells}")
    return result


def cmd_identify(args) -> None:
    from jaxdriver.procedure import Options

    exps = {}
    for d in args.exp_dirs:
        exp = io.load_experiment(d)
        _check_identifiable(exp, d)
        exps[Path(d).resolve().name] = (d, exp)
    if len(exps) != len(args.exp_dirs):
        raise io.InputError(f"{args.exp_dirs[0]}: experiment folders need distinct names")
    if "averaged" in exps and len(exps) > 1:
        raise io.InputError(f"{exps['averaged'][0]}: 'averaged' is the name of the "
                            "averaged data's results; rename the folder")
    averaged = _averaged(exps) if len(exps) > 1 else None
    start = TABLE5 if args.start is None else io.load_params(args.start)
    options = Options(population=args.population, generations=args.generations,
                      max_iter=args.max_iter, refine_only=args.refine_only,
                      strategy=STRATEGIES[args.strategy])
    out = Path(args.out)
    names = list(exps) + (["averaged"] if averaged is not None else [])
    for driver in names:
        ckpt = out / driver / "checkpoint"
        if ckpt.exists() and not args.resume:
            raise io.InputError(f"{ckpt}: an earlier run's checkpoint is there; pass "
                                "--resume to continue it or remove the folder")
    # With several drivers, --bj DIR holds one 'jaxdriver bj' output per driver.
    bj = lambda driver: (None if args.bj is None else
                         args.bj if len(exps) == 1 else Path(args.bj) / driver)
    results = {}
    for driver, (d, exp) in exps.items():
        results[driver] = _identify_one(driver, exp, d, bj(driver), args, start, options,
                                        single=len(exps) == 1)
    if averaged is not None:
        W = float(np.mean([r["params"]["W"] for r in results.values()]))
        _identify_one("averaged", averaged, args.exp_dirs[0], bj("averaged"), args, start,
                      options, fixed_W=W)


# The demo's sizes: --quick identifies one driver on a coarser grid with a smaller
# search (README: how long each form takes); the full form is the benchmark's setting.
DEMO_QUICK = {"drivers": (2,), "Ts": 0.02, "population": 8, "generations": 12,
              "max_iter": 10, "strategy": "lean"}
DEMO_FULL = {"drivers": (1, 2, 3, 4, 5), "Ts": TS_DEFAULT, "population": 16,
             "generations": 40, "max_iter": 30, "strategy": "fast"}


def demo_data(data: Path, truth: Path, drivers, *, seed: int, trials, duration: float,
              Ts: float, resume: bool) -> list[str]:
    """The demo's experiments, ``data / driver<k>`` for each synthetic driver ``k``: one
    forcing for all (from ``seed``; the averaged data needs it), driver ``k``'s noise
    from ``seed + k``; each driver's true parameters in ``truth / driver<k>.json``.
    With ``resume`` an experiment already there is kept. Returns the folder names."""
    names = [f"driver{k}" for k in drivers]
    for k, name in zip(drivers, names):
        if resume and (data / name / "experiment.json").exists():
            _log(f"{name} data: finished before, reused")
        else:
            cmd_generate(argparse.Namespace(
                out_dir=data / name, params=None, driver=k, trials=trials, seed=seed,
                noise_seed=seed + k, duration=duration, Ts=Ts, noise=True))
        io.write_files(truth, {f"{name}.json": io.json_text(SYNTHETIC_DRIVERS[k - 1])})
    return names


def cmd_demo(args) -> None:
    """The built-in study on synthetic data: generate each synthetic driver's 14 trials
    (the same forcing, from ``--seed``; driver k's noise from ``--seed + k``), identify
    each driver (Box-Jenkins, the four steps, separate sets)
    and, with several drivers, their averaged data; print Table 4 and the parameters
    against the truth; draw the figures and write the report."""
    from jaxdriver.report import load_results, mean_vaf, parameter_rows, write_report

    sizes = DEMO_QUICK if args.quick else DEMO_FULL
    pick = lambda k: sizes[k] if getattr(args, k) is None else getattr(args, k)
    out = Path(args.out)
    data, results = out / "data", out / "results"
    if out.exists() and any(out.iterdir()) and not args.resume:
        raise io.InputError(f"{out}: an earlier demo is there; pass --resume to reuse its "
                            "finished stages or choose another --out")
    t0 = time.perf_counter()
    names = demo_data(data, results / "truth", sizes["drivers"], seed=args.seed,
                      trials=args.trials, duration=args.duration, Ts=pick("Ts"),
                      resume=args.resume)
    cmd_identify(argparse.Namespace(
        exp_dirs=[data / n for n in names], out=results, seed=args.seed,
        population=pick("population"), generations=pick("generations"),
        max_iter=pick("max_iter"), bj=None, start=None, refine_only=False, resume=True,
        strategy=sizes["strategy"]))
    report = write_report(results)
    drivers = load_results(results)
    print("\nVAF (%) of all trials, identification / validation window (Table 4)")
    print(f"{'':>9}  {'Box-Jenkins':>15}  {'separate':>15}  {'single':>15}")
    for d in drivers:
        m = mean_vaf(d)
        cells = "  ".join(f"{m.get(k + '_id', np.nan):7.2f}/{m.get(k + '_val', np.nan):7.2f}"
                          for k in ("box_jenkins", "separate", "single"))
        print(f"{d.name:>9}  {cells}")
    print("\nidentified parameters (single set): identified / true, and paper Table 5")
    table5 = dict(parameter_rows(TABLE5))
    for d in drivers:
        truth = {} if d.truth is None else dict(parameter_rows(d.truth))
        print(f"{d.name}:")
        for label, v in parameter_rows(d.results["params"]):
            print(f"  {label:>14}  {v:9.4g} / {truth.get(label, np.nan):9.4g}"
                  f"   Table 5 {table5[label]:9.4g}")
    _log(f"demo finished in {time.perf_counter() - t0:.0f} s; report: {report / 'report.html'}")


def cmd_report(args) -> None:
    from jaxdriver.report import write_report

    out = write_report(args.results_dir, args.out)
    _log(f"wrote {out / 'report.html'}, {out / 'report.md'} and the figures")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, unless the help names it already."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None:
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    fmt = _Help
    ap = argparse.ArgumentParser(
        prog="jaxdriver", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=" ".join(__doc__.split("\n\n")[0].split()),
        epilog="Each command writes nothing on bad input: one line naming the file and the "
               "problem, exit status 2. 'jaxdriver COMMAND --help' describes a command.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add = lambda name, **kw: sub.add_parser(name, formatter_class=fmt, **kw)

    g = add("generate", help="write a synthetic experiment directory")
    g.add_argument("out_dir", type=Path, help="experiment directory to write")
    g.add_argument("--params", type=Path, help="parameter file (default: Table 5)")
    g.add_argument("--driver", type=_driver,
                   help=f"synthetic driver 1..{len(SYNTHETIC_DRIVERS)} instead of --params "
                        "(1 is Table 5)")
    g.add_argument("--trials", help="comma-separated trial names (default: A1..A14)")
    g.add_argument("--seed", type=int, default=0, help="seed of the forcing (and the noise)")
    g.add_argument("--noise-seed", type=int,
                   help="seed of the driver noise (default: --seed); drivers generated with "
                        "one --seed and their own --noise-seed share the forcing, as for "
                        "averaged data")
    g.add_argument("--duration", type=_positive, default=120.0, help="seconds per trial")
    g.add_argument("--Ts", type=_positive, default=TS_DEFAULT, help="sample time, s")
    g.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                   help="driver noise in the steering (default: on)")
    g.set_defaults(func=cmd_generate)

    s = add("simulate", help="noise-free model prediction of an experiment")
    s.add_argument("exp_dir", type=Path, help="experiment directory")
    s.add_argument("--params", type=Path, required=True, help="parameter file (JSON)")
    s.add_argument("--out", type=Path, required=True, help="output directory")
    s.add_argument("--Ts", type=_positive,
                   help="sample time in s, a multiple of the data's (default: the data's)")
    s.set_defaults(func=cmd_simulate)

    b = add("bj", help="Box-Jenkins identification of each trial")
    b.add_argument("exp_dir", type=Path, help="experiment directory")
    b.add_argument("--out", type=Path, required=True, help="output directory")
    b.set_defaults(func=cmd_bj)

    i = add("identify", help="identify each driver's parameters (paper §4.2, Table 3); "
                             "with several drivers also their averaged data")
    i.add_argument("exp_dirs", type=Path, nargs="+", metavar="EXP_DIR",
                   help="experiment directories, one per driver (with measured delta)")
    i.add_argument("--out", type=Path, required=True, help="output directory")
    i.add_argument("--seed", type=int, default=0, help="seed of the evolution strategy")
    i.add_argument("--population", type=_at_least(4), default=16, help="CMA-ES population per step")
    i.add_argument("--generations", type=_at_least(1), default=40, help="CMA-ES generations per step")
    i.add_argument("--max-iter", type=_at_least(1), default=30,
                   help="Levenberg-Marquardt iterations per step at most")
    i.add_argument("--bj", type=Path,
                   help="a 'jaxdriver bj' output to reuse (several experiments: one per "
                        "experiment folder name, and 'averaged', inside it; default: fit)")
    i.add_argument("--start", type=Path,
                   help="parameter file to start from (default: Table 5)")
    i.add_argument("--refine-only", action="store_true",
                   help="skip the evolution strategy: refine the start by gradients alone")
    i.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from OUT's checkpoints")
    i.add_argument("--strategy", choices=sorted(STRATEGIES), default="fast",
                   help="the estimator's program: 'lean' compiles in about half the time, "
                        "its refinement iterations run up to ~1.7x longer")
    i.set_defaults(func=cmd_identify)

    d = add("demo", help="the built-in study: synthetic drivers identified, figures, report")
    d.add_argument("--out", type=Path, default=Path("jaxdriver-demo"),
                   help="output directory")
    d.add_argument("--quick", action="store_true",
                   help=f"one synthetic driver (driver 2) at Ts={DEMO_QUICK['Ts']:g} s with a "
                        f"smaller search (population {DEMO_QUICK['population']}, "
                        f"{DEMO_QUICK['generations']} generations, the lean program) instead "
                        "of all five and their averaged data")
    d.add_argument("--resume", action="store_true",
                   help="continue an interrupted demo in --out, reusing its finished stages")
    d.add_argument("--seed", type=int, default=0,
                   help="seed of the forcing, which every driver shares (the averaged data "
                        "needs it); driver k's noise uses seed + k")
    d.add_argument("--trials", help="comma-separated trial names (default: A1..A14)")
    d.add_argument("--duration", type=_positive, default=120.0, help="seconds per trial")
    d.add_argument("--Ts", type=_positive,
                   help=f"sample time, s (default: {DEMO_QUICK['Ts']:g} with --quick, else "
                        f"{DEMO_FULL['Ts']:g})")
    for opt, what in (("population", "CMA-ES population per step"),
                      ("generations", "CMA-ES generations per step"),
                      ("max-iter", "Levenberg-Marquardt iterations per step at most")):
        key = opt.replace("-", "_")
        d.add_argument(f"--{opt}", type=_at_least(4 if key == "population" else 1),
                       help=f"{what} (default: {DEMO_QUICK[key]} with --quick, else "
                            f"{DEMO_FULL[key]})")
    d.set_defaults(func=cmd_demo)

    r = add("report", help="figures and report (HTML, Markdown) from identification results")
    r.add_argument("results_dir", type=Path, metavar="RESULTS_DIR",
                   help="an 'identify' output (or a demo's results folder)")
    r.add_argument("--out", type=Path, help="where to write (default: RESULTS_DIR/report)")
    r.set_defaults(func=cmd_report)
    return ap


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxdriver")
    except PackageNotFoundError:
        return "unknown"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from jaxdriver.cpu import configure_cpu

    configure_cpu()  # both cores for populations; before JAX's backend starts
    _enable_compilation_cache()
    try:
        args.func(args)
    except (io.InputError, ValueError) as e:
        print(f"jaxdriver: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
