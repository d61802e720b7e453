"""What a Jacobian column costs, by parameter (issue 33's (g) <= 6x (c)), and where one
member's prediction spends its time. One process, compiled once, best of ``--repeat``:

  (1) per trial (default A14, preview, and A5, no target; 120 s at Ts = 0.01, Table 5,
      ``LEAN``): the prediction; the production path's 11 tangents batched against it
      (``prediction_jacobian``'s rule); and each set of parameters differentiated
      alone, the others constants (their tangents symbolic zeros, their paths
      skipped): ``q_delta`` and ``T_t`` (no filter, no ``A_bar`` powers), the noise
      amplitudes (the filter, not ``Phi`` or the LQR gain), and the rest;
  (2) one member over the 14 trials (``--strategy``, default ``fast``): the estimators
      (``lax.map`` per group) against the closed loops (vmapped per group) and the
      whole prediction.

Writes benchmarks/results/tangents.json.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import operator
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import jaxdriver  # noqa: F401  (float64)
from jaxdriver.cli import STRATEGIES
from jaxdriver.closedloop import closed_loop, command_response, estimator, fft_length, predict
from jaxdriver.experiment import PARAM_NAMES, TABLE5
from jaxdriver.plant import LEAN
from jaxdriver.simulate import (
    generate_experiment,
    params_by_vehicle,
    predict_experiment,
    prepare,
)

SETS = {
    "lqr_and_target": ("q_delta", "T_t"),
    "noise": ("V_a", "V_w", "V_p", "W"),
    "delays_preview_neuromuscular": ("tau_vi", "tau_ve", "T_p", "w_nm", "z_nm"),
}
OUT = Path(__file__).resolve().parent / "results" / "tangents.json"


def best(fn, *args, repeat):
    """Best of ``repeat`` runs of ``fn(*args)``, in seconds, after a first (compiling) call."""
    jax.block_until_ready(fn(*args))
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return min(runs)


def tangents_of(names, f):
    """``q -> d f / d q`` along each parameter of ``names``, batched, the other
    parameters held as constants."""
    def run(q, *a):
        sub = {n: getattr(q, n) for n in names}
        basis = jax.tree.map(lambda *x: jnp.stack(x),
                             *({m: jnp.asarray(float(m == n)) for m in names} for n in names))
        return jax.vmap(lambda t: jax.jvp(lambda s: f(q._replace(**s), *a), (sub,), (t,))[1])(
            basis)
    return jax.jit(run)


def by_parameter_set(trial, repeat):
    prepared = prepare(generate_experiment(TABLE5, trials=[trial], seed=0), strategy=LEAN)
    g = prepared.groups[0]
    cond, sig = jax.tree.map(operator.itemgetter(0), (g.cond, g.sig))
    p = params_by_vehicle(TABLE5, prepared.vehicles)[g.vehicles[0]]

    def delta(q, cond, sig):
        return predict(q, cond, sig, g.kind, prepared.Ts).delta

    out = {"prediction_s": best(jax.jit(delta), p, cond, sig, repeat=repeat)}
    out["all_11_batched_s"] = best(tangents_of(PARAM_NAMES, delta), p, cond, sig,
                                   repeat=repeat)
    for label, names in SETS.items():
        out[label + "_s"] = best(tangents_of(names, delta), p, cond, sig, repeat=repeat)
        print(f"{trial} {label}: {out[label + '_s'] * 1e3:.1f} ms", flush=True)
    out["sets_summed_s"] = sum(out[k + "_s"] for k in SETS)
    return out


def member_split(strategy, repeat):
    prepared = prepare(generate_experiment(TABLE5, seed=0), strategy=STRATEGIES[strategy])
    params = params_by_vehicle(TABLE5, prepared.vehicles)
    Ts = prepared.Ts

    def stacked(g, params):
        return jax.tree.map(lambda *a: jnp.stack(a), *(params[v] for v in g.vehicles))

    @jax.jit
    def estimators(params, prepared):
        return [jax.lax.map(lambda a, kind=g.kind: estimator(*a, kind, Ts),
                            (stacked(g, params), g.cond, g.sig)) for g in prepared.groups]

    @jax.jit
    def loops(params, prepared, ests):
        out = []
        for g, est in zip(prepared.groups, ests):
            N = g.sig.f_t.shape[1]
            h = jnp.stack([command_response(jax.tree.map(operator.itemgetter(i), g.cond),
                                            params[v].w_nm, params[v].z_nm, N,
                                            fft_length(N, g.kind), Ts)
                           for i, v in enumerate(g.vehicles)])
            loop = functools.partial(closed_loop, kind=g.kind, Ts=Ts)
            out.append(jax.vmap(loop)(g.sig, h_spectra=h, est=est).delta)
        return out

    ests = estimators(params, prepared)
    return {"strategy": strategy,
            "estimators_s": best(estimators, params, prepared, repeat=repeat),
            "closed_loops_s": best(loops, params, prepared, ests, repeat=repeat),
            "whole_s": best(predict_experiment, params, prepared, repeat=repeat)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", nargs="+", default=["A14", "A5"])
    ap.add_argument("--strategy", choices=sorted(STRATEGIES), default="fast")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    result = {"config": {"date": datetime.date.today().isoformat(), "jax": jax.__version__,
                         "machine": platform.machine(), "repeat": args.repeat,
                         "duration_s": 120.0, "Ts": 0.01, "sets": SETS},
              "by_parameter_set": {t: by_parameter_set(t, args.repeat) for t in args.trials}}
    result["member_split"] = member_split(args.strategy, args.repeat)
    split = result["member_split"]
    print(json.dumps(result["by_parameter_set"], indent=1))
    print(f"one member ({args.strategy}): estimators {split['estimators_s'] * 1e3:.1f} ms, "
          f"closed loops {split['closed_loops_s'] * 1e3:.1f} ms, "
          f"whole {split['whole_s'] * 1e3:.1f} ms")
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
