"""Benchmark: order-5 MISO Box-Jenkins fits with delay search (MODEL.md §10, paper §4.1).

Synthetic trials resembling the experiment: 120 s at 100 Hz, forcing inputs from the
filters of MODEL.md §4 (ZOH, driven by white noise), the steering angle from a random
stable order-5 MISO BJ system with delays (a continuous 5-pole, 4-zero response per
input, ZOH-discretised, then delayed) plus order-5 coloured noise. Each fit is
`fit_trial`: cost on the 75 s identification window, delays searched as `jaxdriver bj`
searches them (`trial_delay_ranges`: 0-39 samples, and on the preview trials A2, A7,
A9, A14 also leads of f_t down to -150 samples).

    python benchmarks/box_jenkins.py           # one 3-input fit + the 14-trial set
    python benchmarks/box_jenkins.py --quick   # one 3-input fit + 3 trials

Then the driver-model tables (issue 36): on the built-in 14-trial experiment of the
driver model (Table 5, driver noise) for seeds 0, 1, 2, the bound against the
noise-free true model, both windows, every trial; once with one noise realisation (a
driver's data, `driver_model`) and once with the mean of five (the paper's averaged
data, `driver_model_averaged`).

Writes benchmarks/results/box_jenkins.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from scipy import signal

import jaxdriver  # noqa: F401  (float64)
from jaxdriver.boxjenkins import FORCING_INPUTS, fit_trial, trial_delay_ranges
from jaxdriver.experiment import TRIALS

TS = 0.01
DURATION = 120.0
U_FAST = 40.0  # m/s, the fast vehicle: scales H_fw (MODEL.md §4)
# Inputs per trial A1-A14 (Table 2: the number of non-zero forcing amplitudes).
INPUTS_PER_TRIAL = [1, 1, 1, 1, 2, 3, 3, 1, 1, 1, 1, 2, 3, 3]
AVERAGED = 5  # drivers in the paper's averaged data
AVERAGED_NOISE_SEED = 1000
NOISE_FRACTION = 0.15  # share of the steering variance that is noise (VAF ~ 85%)
RESULTS = Path(__file__).parent / "results" / "box_jenkins.json"


def _zoh_strictly_proper(num, den):
    """ZOH of a strictly proper response: B multiplies q^-1.. (its q^0 term is zero)."""
    bd, ad, _ = signal.cont2discrete((num, den), TS, method="zoh")
    bd = np.ravel(bd)
    assert abs(bd[0]) <= 1e-9 * np.max(np.abs(bd)), "the response must be strictly proper"
    return bd[1:], ad


def forcing_filters() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """H_ft, H_fv, H_fw of MODEL.md §4, ZOH at TS (their numerators keep leading zeros)."""
    hp = np.polymul([1, 0], [1, 0]), np.polymul([1, 0.1], [1, 0.1])  # (s/(s+0.1))^2
    lp2 = [4.0], np.polymul([1, 2], [1, 2])  # (2/(s+2))^2
    lp3 = [9.0], np.polymul([1, 3], [1, 3])  # (3/(s+3))^2
    ft = np.polymul(hp[0], lp2[0]), np.polymul(hp[1], lp2[1])
    fv = np.polymul(np.polymul(lp3[0], [1, 0]), ft[0]), np.polymul(lp3[1], ft[1])
    fw = np.polymul(np.polymul(lp3[0], [1 / U_FAST, 0, 0]), ft[0]), np.polymul(lp3[1], ft[1])
    out = {}
    for name, (num, den) in zip(FORCING_INPUTS, (ft, fv, fw), strict=True):
        bd, ad, _ = signal.cont2discrete((num, den), TS, method="zoh")
        out[name] = (np.ravel(bd), ad)
    return out


def random_response(rng) -> tuple[np.ndarray, np.ndarray]:
    """A random stable 5-pole, 4-zero continuous response, ZOH: B (5 coeffs), F (monic, 5)."""
    poles = [-rng.uniform(0.5, 5.0)]
    for _ in range(2):
        wn, zeta = rng.uniform(1.0, 15.0), rng.uniform(0.3, 0.9)
        poles += [complex(-zeta * wn, wn * np.sqrt(1 - zeta**2))]
        poles += [poles[-1].conjugate()]
    zeros = -rng.uniform(0.5, 20.0, size=4) * rng.choice([1.0, 1.0, 1.0, -1.0], size=4)
    den = np.real(np.poly(poles))
    num = np.real(np.poly(zeros))
    num = num * den[-1] / num[-1]  # unit static gain
    b, f = _zoh_strictly_proper(num, den)
    return b, f


def synthetic_trial(rng, n_inputs: int):
    """One synthetic trial: (t, delta, forcing, truth) with truth = (B, F, nk, C, D)."""
    n = round(DURATION / TS)
    t = np.arange(n) * TS
    filters = forcing_filters()
    active = list(rng.choice(len(FORCING_INPUTS), size=n_inputs, replace=False))
    forcing = {}
    for j, name in enumerate(FORCING_INPUTS):
        if j in active:
            b, a = filters[name]
            forcing[name] = signal.lfilter(b, a, rng.standard_normal(n))
        else:
            forcing[name] = np.zeros(n)  # as in a trial whose amplitude is zero
    det = np.zeros(n)
    B, F, nk = [], [], []
    for name in FORCING_INPUTS:
        if not np.any(forcing[name]):
            continue
        b, f = random_response(rng)
        k = int(rng.integers(8, 25)) + 1  # driver delay 0.08-0.25 s, +1 from the ZOH
        contrib = signal.lfilter(np.r_[np.zeros(k), b], f, forcing[name])
        gain = 1.0 / np.std(contrib)  # comparable contributions of each input
        B.append(b * gain)
        F.append(f)
        nk.append(k)
        det += gain * contrib
    # Coloured noise like a driver's remnant in closed loop: a low-frequency wander (three
    # poles at 0.3-3 rad/s, three zeros at 1-20 rad/s) through neuromuscular-like
    # dynamics (a pair at 8-12 rad/s), matched-z at TS; two more C roots near the origin.
    low_poles = rng.uniform(0.3, 3.0, size=3)
    zeros = rng.uniform(1.0, 20.0, size=3)
    w_nm, z_nm = rng.uniform(8.0, 12.0), rng.uniform(0.4, 0.7)
    nm_pair = np.exp(TS * w_nm * complex(-z_nm, np.sqrt(1 - z_nm**2)))
    D = np.real(np.poly([*np.exp(-TS * low_poles), nm_pair, np.conj(nm_pair)]))
    C = np.real(np.poly([*np.exp(-TS * zeros), *rng.uniform(-0.5, 0.5, size=2)]))
    noise = signal.lfilter(C, D, rng.standard_normal(n))
    noise *= np.sqrt(NOISE_FRACTION / (1 - NOISE_FRACTION)) * np.std(det) / np.std(noise)
    return t, det + noise, forcing, (B, F, nk, C, D)


def time_trial(t, delta, forcing, preview=False):
    t0 = time.perf_counter()
    _, summary = fit_trial(t, delta, forcing, order=5,
                           nk_range=trial_delay_ranges(TS, preview))
    return time.perf_counter() - t0, summary


def driver_table(seeds, averaged: int = 1) -> list[dict]:
    """Issue 36's table: on the built-in 14-trial experiment (Table 5, driver noise) of
    each seed, per trial the VAF of the noise-free true model and of the bound (the
    simulated `fit_trial` model) on both windows, the gap's two parts (the bound's
    deterministic error variance and twice its covariance with the noise, in points of
    the steering's variance), and the largest root modulus of the bound's F_i, C, D.

    ``averaged > 1``: the steering is the mean of that many noise realisations of the
    same driver and forcing (the paper's averaged data, noise variance / ``averaged``;
    noise seeds ``AVERAGED_NOISE_SEED + 10 seed + k``, distinct from every seed's own)."""
    from jaxdriver.experiment import TABLE5
    from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW, vaf, window_mask
    from jaxdriver.simulate import generate_experiment

    rows = []
    for seed in seeds:
        clean = generate_experiment(TABLE5, seed=seed, noise=False)
        noise_seeds = ([seed] if averaged == 1 else
                       [AVERAGED_NOISE_SEED + 10 * seed + k for k in range(averaged)])
        noisy = [generate_experiment(TABLE5, seed=seed, noise_seed=s) for s in noise_seeds]
        for name, trial in clean.trials.items():
            t = clean.time(name)
            forcing = {"f_t": trial.f_t, "f_v": trial.f_v, "f_w": trial.f_w}
            delta = np.mean([e.trials[name].delta for e in noisy], axis=0)
            model, summary = fit_trial(t, delta, forcing,
                                       nk_range=trial_delay_ranges(clean.Ts,
                                                                   trial.spec.uses_preview))
            row = {"seed": seed, "trial": name, "nk": summary["nk"],
                   "bound_vaf_id": summary["vaf_id"], "bound_vaf_val": summary["vaf_val"]}
            sim = model.simulate(np.stack([forcing[k] for k in summary["inputs"]], axis=1))
            for key, window in (("id", ID_WINDOW), ("val", VAL_WINDOW)):
                mask = window_mask(t, window)
                y, c = delta[mask], trial.delta[mask]
                row[f"true_vaf_{key}"] = vaf(y, c)
                # The gap's parts: with sim = c + err and y = c + noise,
                # VAF(bound) - VAF(true) = (2 cov(err, noise) - var(err)) / var(y).
                err, noise = sim[mask] - c, y - c
                row[f"err_var_pts_{key}"] = 100 * float(np.var(err) / np.var(y))
                row[f"err_noise_cov2_pts_{key}"] = 100 * float(
                    2 * np.mean((err - err.mean()) * (noise - noise.mean())) / np.var(y))
            row["max_root"] = max(float(np.max(np.abs(np.roots(p)))) if len(p) > 1 else 0.0
                                  for p in (*model.F, model.C, model.D))
            rows.append(row)
            tag = "avg " if averaged > 1 else ""
            print(f"{tag}seed {seed} {name:>4}  true {row['true_vaf_id']:6.2f} / "
                  f"{row['true_vaf_val']:6.2f}   bound {row['bound_vaf_id']:6.2f} / "
                  f"{row['bound_vaf_val']:6.2f}   max |root| {row['max_root']:.4f}", flush=True)
    return rows


def summarise(table) -> dict:
    """The bound against the noise-free true model over a table's fits: validation gap
    (bound minus true model, points) median and worst, how many fits fall more than 5
    points below on validation and below at all on identification (issue 36's test)."""
    if not table:
        return {}
    gaps = [r["bound_vaf_val"] - r["true_vaf_val"] for r in table]
    return {"fits": len(table), "val_gap_median": float(np.median(gaps)),
            "val_gap_worst": float(min(gaps)),
            "val_more_than_5_below": sum(g < -5 for g in gaps),
            "id_below": sum(r["bound_vaf_id"] < r["true_vaf_id"] for r in table),
            "id_gap_worst": float(min(r["bound_vaf_id"] - r["true_vaf_id"] for r in table))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 trials instead of 14")
    parser.add_argument("--driver-seeds", default="0,1,2",
                        help="seeds of the driver-model tables (empty: skip them)")
    parser.add_argument("--averaged", type=int, default=AVERAGED,
                        help="noise realisations in the averaged-data table (< 2: skip it)")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(20200401)

    t, delta, forcing, truth = synthetic_trial(rng, 3)
    single_s, single = time_trial(t, delta, forcing)

    names = list(TRIALS)[4:7] if args.quick else list(TRIALS)
    rows = []
    t_all = time.perf_counter()
    for name in names:
        n_inputs = INPUTS_PER_TRIAL[int(name[1:]) - 1]
        preview = TRIALS[name].uses_preview
        t, delta, forcing, truth = synthetic_trial(rng, n_inputs)
        seconds, summary = time_trial(t, delta, forcing, preview)
        rows.append({"trial": name, "n_inputs": n_inputs, "preview": preview,
                     "seconds": seconds, "true_nk": truth[2]} | summary)
    total_s = time.perf_counter() - t_all

    print(f"single 3-input fit (75 s window, delays 0-39): {single_s:.2f} s, nk={single['nk']}")
    print(
        f"{'trial':>5} {'inputs':>6} {'s':>6} {'nk':>14} {'true nk':>14} {'VAF id':>7} {'VAF val':>7}"
    )
    for r in rows:
        print(
            f"{r['trial']:>5} {r['n_inputs']:>6} {r['seconds']:6.2f} {r['nk']!s:>14} "
            f"{r['true_nk']!s:>14} {r['vaf_id']:7.2f} {r['vaf_val']:7.2f}"
        )
    print(f"{len(rows)} trials: {total_s:.2f} s")

    seeds = [int(x) for x in args.driver_seeds.split(",") if x]
    tables = {}
    kinds = [("driver_model", 1)]
    if args.averaged > 1:
        kinds.append(("driver_model_averaged", args.averaged))
    for key, averaged in kinds:
        t0 = time.perf_counter()
        table = driver_table(seeds, averaged)
        tables[key] = {"seeds": seeds, "averaged": averaged,
                       "seconds": time.perf_counter() - t0,
                       "summary": summarise(table), "trials": table}
        if table:
            print(f"{key}: {tables[key]['summary']}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "box_jenkins",
        "quick": args.quick,
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
        "settings": {"ts": TS, "duration_s": DURATION, "order": 5,
                     "delays": {k: [r.start, r.stop - 1]
                                for k, r in trial_delay_ranges(TS, True).items()}},
        "single_fit_3_inputs_s": single_s,
        "single_fit_summary": single,
        "trials_total_s": total_s,
        "trials": rows,
    } | tables
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
