"""jaxdriver: predict how a human driver steers, from Nash & Cole's driver model with
sensory dynamics (optimal control and Kalman filtering through vision, canals and
otoliths), in JAX.

    jaxdriver demo [--out DIR] [--seed N] [--trials A1,A7]   the built-in study
    jaxdriver generate OUT_DIR [--params P.json] [--trials A1,A7] [--seed N]
                       [--duration 120] [--Ts 0.01] [--noise/--no-noise]
    jaxdriver simulate EXP_DIR --params P.json --out OUT_DIR [--Ts TS]
    jaxdriver bj EXP_DIR --out OUT_DIR

Bad input gives one line naming the file and the problem, exit status 2.

Compiled programs are kept on disk between runs (``compilation_cache_dir``), so a
command run again on data of the same shape skips most of its compile time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from jaxdriver import io
from jaxdriver.experiment import TABLE5, TS_DEFAULT, Experiment
from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW, vaf, window_mask

EXIT_INPUT = 2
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


def _params(path) -> dict:
    return TABLE5 if path is None else io.load_params(path)


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def cmd_generate(args) -> None:
    from jaxdriver.simulate import generate_experiment

    table = _params(args.params)
    trials = None if args.trials is None else [t.strip() for t in args.trials.split(",") if t]
    _log(f"generating {len(trials or range(14))} trial(s), {args.duration:g} s at Ts={args.Ts:g}"
         f" ({'with' if args.noise else 'without'} driver noise) ...")
    t0 = time.perf_counter()
    exp = generate_experiment(table, trials=trials, seed=args.seed, duration=args.duration,
                              Ts=args.Ts, noise=args.noise)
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


def cmd_bj(args) -> None:
    from jaxdriver.boxjenkins import fit_trial, trial_delay_ranges

    exp = io.load_experiment(args.exp_dir)
    files, summary = {}, {"Ts": exp.Ts, "trials": {}}
    for name, trial in exp.trials.items():
        if trial.delta is None:
            raise io.InputError(f"{args.exp_dir}: trial {name} has no measured 'delta' column")
        _log(f"Box-Jenkins {name} ...")
        forcing = {"f_t": trial.f_t, "f_v": trial.f_v, "f_w": trial.f_w}
        try:
            model, entry = fit_trial(exp.time(name), trial.delta, forcing,
                                     nk_range=trial_delay_ranges(exp.Ts, trial.spec.uses_preview))
        except ValueError as e:
            raise io.InputError(f"{args.exp_dir}: trial {name}: {e}") from None
        files[f"{name}.json"] = io.json_text(model.to_dict())
        summary["trials"][name] = entry
    files["summary.json"] = io.json_text(summary)
    io.write_files(args.out, files)
    for name, e in summary["trials"].items():
        val = "   n/a" if e.get("vaf_val") is None else f"{e['vaf_val']:6.2f}"
        print(f"{name:>4}  VAF id {e['vaf_id']:6.2f} %  val {val} %")


def cmd_demo(args) -> None:
    """The built-in study on synthetic data: generate the 14 trials with Table 5, predict
    them with the same parameters, and fit the Box-Jenkins bound of each."""
    out = Path(args.out)
    exp_dir, sim_dir, bj_dir = out / "experiment", out / "simulation", out / "boxjenkins"
    cmd_generate(argparse.Namespace(out_dir=exp_dir, params=None, trials=args.trials,
                                    seed=args.seed, duration=120.0, Ts=TS_DEFAULT, noise=True))
    params_file = out / "table5.json"
    io.write_files(out, {"table5.json": io.json_text(TABLE5)})
    cmd_simulate(argparse.Namespace(exp_dir=exp_dir, params=params_file, out=sim_dir, Ts=None))
    cmd_bj(argparse.Namespace(exp_dir=exp_dir, out=bj_dir))
    sim = json.loads((sim_dir / "summary.json").read_text())["trials"]
    bj = json.loads((bj_dir / "summary.json").read_text())["trials"]
    print("\nvalidation window (90-115 s): model with Table 5 vs the Box-Jenkins bound")
    for name in bj:
        print(f"{name:>4}  model {sim[name]['vaf_val']:6.2f} %   "
              f"bound {bj[name]['vaf_val']:6.2f} %")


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
    g.add_argument("--trials", help="comma-separated trial names (default: A1..A14)")
    g.add_argument("--seed", type=int, default=0, help="seed of the forcing and the noise")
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

    d = add("demo", help="run the built-in study on synthetic data")
    d.add_argument("--out", type=Path, default=Path("jaxdriver-demo"),
                   help="output directory")
    d.add_argument("--seed", type=int, default=0, help="seed of the synthetic experiment")
    d.add_argument("--trials", help="comma-separated trial names (default: A1..A14)")
    d.set_defaults(func=cmd_demo)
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
