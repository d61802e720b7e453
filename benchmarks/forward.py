"""Forward-model benchmark (issue 2): the 14-trial noise-free prediction at Ts = 0.01
with the Table 5 parameters, side by side in one run:

  (a) a straightforward scipy baseline: dense augmented plant, scipy DARE, dlsim
      (tests/dense_reference.py);
  (b) jaxdriver, one parameter set;
  (c) jaxdriver, per member of a vmapped population of 100;
  (d) jaxdriver value_and_grad of a scalar loss, per member of the population;
  (e) for reference, one parameter set at coarser sample times (the recorded signals
      decimated, as ``jaxdriver simulate --Ts``) and the VAF of that prediction
      against the Ts = 0.01 one, per trial (the smallest is reported);
  (f) for reference, (c) again with the arrays sized for a narrower search box
      (``prepare(..., bounds=NARROW)``): the fixed shapes, and so the cost, follow the
      bounds on the delays and the preview time;
  (g) jaxdriver ``prediction_jacobian`` (13 columns: the eleven parameters, q_delta and
      T_t per vehicle; 11 tangents), per member of a population (``jacobian_population``);
  (c') (c) with the other estimator strategy (``FAST`` against ``LEAN``), the run-time
      side of the compile-time trade.

Cold compiles: (b), (d) and (g) each in a fresh process without a compilation cache
(``compile.py``'s child), for the strategy benchmarked; the first calls of (c), (d) and
(g) in this process are printed as well.

Each timing is the best of three runs, the baseline's as well as jaxdriver's (every
run of (a), (c) and (d) is in the JSON); the runs of (a), (c) and (d) alternate, so
that the machine's drift over the minutes of a run (1.5x and more, here) moves all
three alike.
Prints a table and writes benchmarks/results/forward.json. ``--quick`` shortens the
trials and the population for a smoke run; ``--strategy`` picks the estimator
(default: ``prepare``'s); ``--no-cold`` skips the fresh-process compiles.

The baseline runs in a child process with OpenBLAS's default threads (both cores for
scipy's LAPACK), jaxdriver here with its own settings (single-threaded OpenBLAS, one
JAX device per core); the child gets the same forcing signals.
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

# What the user chose for OpenBLAS before jaxdriver sets its default; the baseline
# child gets that (or the library default, all cores).
_USER_OPENBLAS = os.environ.get("OPENBLAS_NUM_THREADS")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxdriver  # noqa: E402

jaxdriver.configure_cpu()  # a JAX device per core, single-threaded OpenBLAS

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import dense_reference as ref  # noqa: E402

from jaxdriver.experiment import (  # noqa: E402
    SEARCH_BOUNDS,
    TABLE5,
    TRIALS,
    DriverParams,
    Experiment,
    TrialData,
    params_for_vehicle,
)
from jaxdriver.forcing import generate_forcing  # noqa: E402
from jaxdriver.metrics import vaf  # noqa: E402
from jaxdriver.cli import STRATEGIES  # noqa: E402
from jaxdriver.population import (  # noqa: E402
    jacobian_population,
    map_population,
    predict_population,
)
from jaxdriver.simulate import params_by_vehicle, predict_experiment, prepare  # noqa: E402


REPEAT = 3  # runs per timing, the best taken: one run varies by 20 % and more here


def timed(fn, repeat=REPEAT):
    """``(best seconds, output, every run's seconds)`` of ``fn`` run ``repeat`` times."""
    runs = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return min(runs), out, runs


def experiment(duration, Ts, seed=0):
    n = round(duration / Ts)
    key = jax.random.PRNGKey(seed)
    trials = {}
    for i, (name, spec) in enumerate(TRIALS.items()):
        f = generate_forcing(jax.random.fold_in(key, i), spec, n, Ts)
        trials[name] = TrialData(spec, *(np.asarray(x) for x in (f.f_t, f.f_v, f.f_w, f.f_v_dot)))
    return Experiment(Ts, trials)


# (f): a narrower search box (delays 0.1-0.3 s, preview up to 1 s) around Table 5.
NARROW = dict(SEARCH_BOUNDS, tau_vi=(0.1, 0.3), tau_ve=(0.1, 0.3), T_p=(0.1, 1.0))


def population(size, seed=0, bounds=SEARCH_BOUNDS):
    """Table 5 perturbed within the search box, per vehicle."""
    rng = np.random.default_rng(seed)
    out = {}
    for v in ("fast", "slow"):
        base = params_for_vehicle(TABLE5, v)
        vals = {}
        for k, x in base.items():
            lo, hi = bounds[k]
            vals[k] = np.clip(x * np.exp(0.1 * rng.normal(size=size)), lo, hi)
            if k == "T_t":
                vals[k] = np.clip(x + 0.05 * rng.normal(size=size), lo, hi)
        out[v] = DriverParams.make(**vals)
    return out


SIGNALS = ("f_t", "f_v", "f_v_dot", "f_w")


def baseline(exp):
    """(a): the scipy reference of every trial; returns {trial: delta}."""
    out = {}
    for name, trial in exp.trials.items():
        spec = trial.spec
        signals = {k: getattr(trial, k) for k in SIGNALS}
        veh = {k: getattr(spec.vehicle, k) for k in ("m", "l_f", "l_r", "C_f", "C_r", "I",
                                                     "G", "U")}
        out[name] = ref.delta_sim(params_for_vehicle(TABLE5, spec.vehicle_name), veh,
                                  spec.W_t, spec.W_v, spec.W_w, spec.preview, signals, exp.Ts)
    return out


def baseline_in_child(exp):
    """One timed run of `baseline` in a fresh process with OpenBLAS's default threading,
    after one untimed trial (the first run in a process was the slowest); returns
    ``(seconds, {trial: delta})``."""
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "in.npz"
        np.savez(data, Ts=exp.Ts, **{f"{n}:{k}": getattr(t, k)
                                     for n, t in exp.trials.items() for k in SIGNALS})
        env = dict(os.environ)
        env["OPENBLAS_NUM_THREADS"] = _USER_OPENBLAS or str(os.cpu_count() or 1)
        subprocess.run([sys.executable, __file__, "--baseline-child", tmp], env=env,
                       check=True)
        res = np.load(Path(tmp) / "out.npz")
        return float(res["seconds"]), {n: res[n] for n in exp.trials}


def _baseline_child(tmp):
    data = np.load(Path(tmp) / "in.npz")
    names = sorted({k.split(":")[0] for k in data.files if ":" in k}, key=lambda n: int(n[1:]))
    trials = {n: TrialData(TRIALS[n], **{k: data[f"{n}:{k}"] for k in SIGNALS})
              for n in names}
    first = next(iter(trials))
    baseline(Experiment(float(data["Ts"]), {first: trials[first]}))  # warm-up, untimed
    seconds, out, _ = timed(lambda: baseline(Experiment(float(data["Ts"]), trials)), 1)
    np.savez(Path(tmp) / "out.npz", seconds=seconds, **out)


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "--baseline-child":
        return _baseline_child(sys.argv[2])
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--population", type=int, default=100)
    ap.add_argument("--jacobian-population", type=int, default=16)
    ap.add_argument("--strategy", choices=("fast", "lean"), default=None,
                    help="estimator strategy (default: prepare's)")
    ap.add_argument("--no-cold", action="store_true",
                    help="skip the cold compiles in fresh processes")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/forward.json")
    args = ap.parse_args()
    Ts = 0.01
    duration = 20.0 if args.quick else 120.0
    pop_size = 8 if args.quick else args.population
    exp = experiment(duration, Ts)
    print(f"14 trials x {duration:g} s at Ts={Ts}; population {pop_size}; "
          f"{jax.device_count()} JAX device(s)", flush=True)

    if args.strategy is None:
        default = prepare.__kwdefaults__["strategy"]
        args.strategy = next(k for k, v in STRATEGIES.items() if v == default)
    other = next(k for k in STRATEGIES if k != args.strategy)
    prepared = prepare(exp, strategy=STRATEGIES[args.strategy])
    prep_other = prepare(exp, strategy=STRATEGIES[other])
    print(f"estimator strategy {args.strategy} (c' with {other})", flush=True)
    single = params_by_vehicle(TABLE5, prepared.vehicles)
    f_b = jax.jit(predict_experiment)
    t0 = time.perf_counter()
    jax.block_until_ready(f_b(single, prepared))
    compile_b = time.perf_counter() - t0
    pop = population(pop_size)
    f_c = predict_population  # jitted
    t0 = time.perf_counter()
    jax.block_until_ready(f_c(pop, prepared))
    compile_c = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(f_c(pop, prep_other))
    compile_c2 = time.perf_counter() - t0
    jac_size = min(pop_size, args.jacobian_population)
    pop_g = jax.tree.map(lambda x: x[:jac_size], pop)
    t0 = time.perf_counter()
    jax.block_until_ready(jacobian_population(pop_g, prepared))
    compile_g = time.perf_counter() - t0

    weights = {n: jnp.asarray(np.random.default_rng(1).normal(size=t.n_samples))
               for n, t in exp.trials.items()}

    def loss(q):
        preds = predict_experiment(q, prepared)
        return sum(jnp.mean(weights[n] * preds[n].delta) for n in preds)

    vg = jax.value_and_grad(loss)
    f_d = jax.jit(lambda q: map_population(vg, q))
    t0 = time.perf_counter()
    jax.block_until_ready(f_d(pop))
    compile_d = time.perf_counter() - t0

    # (a), (c), (c'), (d) and (g), alternated run by run.
    runs_a, runs_c, runs_c2, runs_d, runs_g = [], [], [], [], []
    for _ in range(REPEAT):
        seconds, ref_delta = baseline_in_child(exp)
        runs_a.append(seconds)
        runs_c.append(timed(lambda: f_c(pop, prepared), repeat=1)[0])
        runs_c2.append(timed(lambda: f_c(pop, prep_other), repeat=1)[0])
        runs_d.append(timed(lambda: f_d(pop), repeat=1)[0])
        runs_g.append(timed(lambda: jacobian_population(pop_g, prepared), repeat=1)[0])
    t_a, t_c, t_c2, t_d = min(runs_a), min(runs_c), min(runs_c2), min(runs_d)
    g_member = min(runs_g) / jac_size
    print(f"(a) scipy baseline: {t_a:.2f} s (best of {_runs(runs_a)})", flush=True)

    t_b, out_b, _ = timed(lambda: f_b(single, prepared))
    err = max(np.abs(np.asarray(out_b[n].delta) - ref_delta[n]).max() / np.abs(ref_delta[n]).max()
              for n in exp.trials)
    print(f"(b) jaxdriver single: {t_b:.3f} s (compile {compile_b:.1f} s); max rel. diff to "
          f"baseline {err:.1e}", flush=True)

    print(f"(c) population: {t_c:.2f} s total (best of {_runs(runs_c)}), "
          f"{t_c / pop_size * 1e3:.1f} ms per member", flush=True)
    print(f"(c') population, {other}: {t_c2:.2f} s total (best of {_runs(runs_c2)}), "
          f"{t_c2 / pop_size * 1e3:.1f} ms per member", flush=True)
    print(f"(d) value_and_grad: {t_d:.2f} s total (best of {_runs(runs_d)}), "
          f"{t_d / pop_size * 1e3:.1f} ms per member", flush=True)
    print(f"(g) Jacobian: {g_member * jac_size:.2f} s for {jac_size} (best of "
          f"{_runs(runs_g)}), {g_member * 1e3:.1f} ms per member, "
          f"{g_member / (t_c / pop_size):.1f}x (c)", flush=True)

    # (f) the population with shapes sized for a narrower search box.
    prep_f = prepare(exp, bounds=NARROW)
    pop_f = population(pop_size, bounds=NARROW)
    t0 = time.perf_counter()
    jax.block_until_ready(f_c(pop_f, prep_f))
    compile_f = time.perf_counter() - t0
    t_f, _, _ = timed(lambda: f_c(pop_f, prep_f))
    sizes_f = {g.kind.sizes.n_state for g in prep_f.groups}
    sizes_c = {g.kind.sizes.n_state for g in prepared.groups}
    print(f"(f) population, narrower box: {t_f / pop_size * 1e3:.1f} ms per member "
          f"({t_a / (t_f / pop_size):.1f}x the baseline); state sizes {sorted(sizes_f)} "
          f"instead of {sorted(sizes_c)}", flush=True)

    # (e) coarser sample times, one parameter set.
    coarse = {}
    for Ts_c in (0.02, 0.05):
        m = round(Ts_c / Ts)
        prep_c = prepare(exp.decimated(Ts_c))
        single_c = params_by_vehicle(TABLE5, prep_c.vehicles)
        f_e = jax.jit(predict_experiment)
        jax.block_until_ready(f_e(single_c, prep_c))
        t_e, out_e, _ = timed(lambda: f_e(single_c, prep_c))
        vafs = {n: vaf(np.asarray(out_b[n].delta)[::m], np.asarray(out_e[n].delta))
                for n in exp.trials}
        worst = min(vafs, key=vafs.get)
        coarse[str(Ts_c)] = {"single_s": t_e, "ratio_a_over_single": t_a / t_e,
                             "min_vaf_vs_Ts_0.01": vafs[worst], "min_vaf_trial": worst,
                             "vaf_vs_Ts_0.01": vafs}
        print(f"(e) Ts={Ts_c}: one set {t_e:.3f} s ({t_a / t_e:.1f}x the baseline); VAF vs "
              f"Ts=0.01 >= {vafs[worst]:.2f} % (worst {worst})", flush=True)

    # Cold compiles, each program in a fresh process without a compilation cache.
    cold = {}
    if not args.no_cold:
        from compile import measure
        for program in ("b", "d", "g"):
            r = measure(program, args.strategy, duration)
            cold[program] = r["compile_s"]
            print(f"({program}) cold compile, fresh process: {r['compile_s']:.1f} s",
                  flush=True)

    result = {
        "config": {"Ts": Ts, "duration_s": duration, "trials": 14, "population": pop_size,
                   "jacobian_population": jac_size, "strategy": args.strategy,
                   "devices": jax.device_count(),
                   "baseline_openblas_threads": _USER_OPENBLAS or os.cpu_count(),
                   "machine": platform.processor() or platform.machine(),
                   "jax": jax.__version__, "date": time.strftime("%Y-%m-%d")},
        "repeat": REPEAT,
        "a_c_d_alternated": True,
        "a_scipy_baseline_s": t_a,
        "a_runs_s": runs_a,
        "b_single_s": t_b,
        "b_compile_s": compile_b,
        "b_max_rel_diff_to_baseline": err,
        "c_population_total_s": t_c,
        "c_per_member_s": t_c / pop_size,
        "c_runs_s": runs_c,
        "c_compile_s": compile_c,
        "c_other_strategy": {"strategy": other, "total_s": t_c2, "per_member_s": t_c2 / pop_size,
                             "runs_s": runs_c2, "first_call_s": compile_c2,
                             "ratio_a_over_c": t_a / (t_c2 / pop_size)},
        "d_value_and_grad_total_s": t_d,
        "d_per_member_s": t_d / pop_size,
        "d_runs_s": runs_d,
        "d_compile_s": compile_d,
        "g_jacobian_per_member_s": g_member,
        "g_runs_s": runs_g,
        "g_first_call_s": compile_g,
        "ratio_g_over_c": g_member / (t_c / pop_size),
        "cold_compile_s": cold,
        "ratio_a_over_b": t_a / t_b,
        "ratio_a_over_c": t_a / (t_c / pop_size),
        "ratio_d_over_c": t_d / t_c,
        "e_coarse_Ts": coarse,
        "f_narrow_box": {"bounds": {k: NARROW[k] for k in ("tau_vi", "tau_ve", "T_p")},
                         "per_member_s": t_f / pop_size, "compile_s": compile_f,
                         "ratio_a_over_f": t_a / (t_f / pop_size),
                         "state_sizes": sorted(sizes_f), "default_state_sizes": sorted(sizes_c)},
    }
    print()
    print(f"{'':32s}{'seconds':>10s}{'a / x':>10s}")
    for label, t in (("(a) scipy baseline", t_a), ("(b) jaxdriver, one set", t_b),
                     ("(c) population, per member", t_c / pop_size),
                     (f"(c') population, {other}", t_c2 / pop_size),
                     ("(d) value_and_grad, per member", t_d / pop_size),
                     ("(g) Jacobian, per member", g_member)):
        print(f"{label:32s}{t:10.3f}{t_a / t:10.1f}")
    print(f"(d) / (c) = {t_d / t_c:.2f}; (g) / (c) = {g_member / (t_c / pop_size):.2f}")
    if cold:
        print("cold compiles: " + ", ".join(f"({k}) {v:.1f} s" for k, v in cold.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


def _runs(runs):
    return ", ".join(f"{t:.2f}" for t in runs) + " s"


if __name__ == "__main__":
    main()
