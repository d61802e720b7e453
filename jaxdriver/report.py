"""The study's figures and report, from saved results (paper §5: Figs. 7-9, Tables 4-5).

A results folder is what ``jaxdriver identify`` writes (and ``jaxdriver demo``): per
driver ``RESULTS/<driver>/results.json`` and ``predictions.npz`` (``averaged`` for the
averaged data) and, where the true parameters are known (the demo's synthetic drivers),
``RESULTS/truth/<driver>.json``. `write_report` draws every figure (PNG and PDF) and
writes ``report.md`` and ``report.html`` (figures embedded) into ``RESULTS/report/``.

The figures use matplotlib's object API (``Figure``), so drawing them changes no
global matplotlib state of the caller.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import html
import zipfile
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy import signal

from jaxdriver import io
from jaxdriver.experiment import PARAM_NAMES, PARAM_UNITS, TABLE5
from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW

__all__ = ["DriverResults", "draw_figures", "load_results", "summary", "write_report"]

PREDICTIONS_FILE = "predictions.npz"  # written by ``jaxdriver identify``
MODELS = ("box_jenkins", "separate", "single")
MODEL_LABELS = {"box_jenkins": "Box-Jenkins", "separate": "separate sets",
                "single": "single set"}
COLOURS = {"box_jenkins": "0.55", "separate": "tab:orange", "single": "tab:blue",
           "measured": "0.3", "truth": "tab:red"}
# Paper Table 4 (five human drivers and their averaged data): mean VAF (%), windows
# (a) 15-90 s and (b) 90-115 s, for Box-Jenkins, separate and single sets.
PAPER_TABLE4 = {
    "1": (76.6, 69.7, 71.1, 64.7, 59.7, 59.6),
    "2": (81.1, 80.6, 79.3, 78.3, 70.8, 71.7),
    "3": (74.0, 71.2, 70.6, 66.3, 64.0, 61.8),
    "4": (64.2, 68.3, 59.5, 63.7, 52.4, 58.0),
    "5": (79.2, 72.4, 77.2, 66.6, 69.7, 63.6),
    "averaged": (88.6, 88.8, 86.6, 86.2, 81.8, 83.4),
}
# Single-input trials, the forcing each has (for the frequency responses).
SINGLE_INPUT = {"A1": "f_t", "A3": "f_v", "A4": "f_w", "A8": "f_t", "A10": "f_v",
                "A11": "f_w"}
FORCING_UNITS = {"f_t": "m", "f_v": "m/s^2", "f_w": "rad/s"}
_WELCH_SECONDS = 20.0  # segment length of the frequency-response estimate


@dataclasses.dataclass(frozen=True)
class DriverResults:
    """One driver's saved identification: ``results`` (``results.json``),
    ``predictions[trial][column]`` (columns ``t, f_t, f_v, f_w, delta, single,
    separate``: time, forcing, measured and predicted steering) and ``truth`` (a
    parameter table, or None)."""

    name: str
    results: dict
    predictions: dict
    truth: dict | None

    @property
    def trials(self) -> list[str]:
        return list(self.results["vaf"])


def _trial_order(name: str):
    """A1, A2, ..., A10: by the number after the letter; other names after, by name."""
    number = name[1:]
    return (not number.isdigit(), int(number) if number.isdigit() else 0, name)


def _driver_order(name: str):
    return (name == "averaged", len(name), name)


def load_results(directory) -> list[DriverResults]:
    """Every driver's results under ``directory`` (individual drivers by name, then
    ``averaged``); InputError naming the file on anything missing or malformed."""
    directory = Path(directory)
    if not directory.is_dir():
        raise io.InputError(f"{directory}: not a folder")
    found = sorted((p.parent for p in directory.glob("*/results.json")),
                   key=lambda p: _driver_order(p.name))
    if not found:
        raise io.InputError(f"{directory}: no <driver>/results.json of 'jaxdriver identify' "
                            "in it")
    out = []
    for d in found:
        results = io.read_json(d / "results.json")
        for key in ("params", "steps", "vaf"):
            if not isinstance(results, dict) or key not in results:
                raise io.InputError(f"{d / 'results.json'}: no '{key}': not a result of "
                                    "'jaxdriver identify'")
        path = d / PREDICTIONS_FILE
        if not path.exists():
            raise io.InputError(f"{path}: file not found")
        preds: dict = {}
        try:
            with np.load(path) as data:
                for key in data.files:
                    trial, column = key.split("_", 1)
                    preds.setdefault(trial, {})[column] = data[key]
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise io.InputError(f"{path}: not a predictions file ({e})") from None
        truth_path = directory / "truth" / f"{d.name}.json"
        truth = io.load_params(truth_path) if truth_path.exists() else None
        out.append(DriverResults(d.name, results, preds, truth))
    return out


# ----------------------------------------------------------------------------------------
# Numbers drawn from the results.


def parameter_rows(table: dict) -> list[tuple[str, float]]:
    """``(label, value)`` of a parameter table, per vehicle where it has one value per
    vehicle (``q_delta (fast)``); the fast vehicle's ``T_t`` (held at 0) left out."""
    rows = []
    for name in PARAM_NAMES:
        v = table[name]
        if isinstance(v, dict):
            rows += [(f"{name} ({veh})", float(x)) for veh, x in sorted(v.items())
                     if not (name == "T_t" and veh == "fast")]
        else:
            rows.append((name, float(v)))
    return rows


def standard_errors(results: dict) -> dict[str, float]:
    """Approximate standard error of each parameter of the single set: from the last
    step that freed it (``W``'s scaled by the noise ratio where step 1 scaled ``W``)."""
    out = {}
    for record in results["steps"].values():
        for label, se in record.get("standard_errors", {}).items():
            out[label] = se * (record["noise_ratio"] if label == "W"
                               and "noise_ratio" in record else 1.0)
    return out


def _label_value(table: dict, label: str) -> float | None:
    name, _, veh = label.partition(" (")
    v = table.get(name)
    if isinstance(v, dict):
        return v.get(veh.rstrip(")"))
    return v


def _mean_value(v) -> float:
    """A parameter-file value: a number, or the mean of its per-vehicle values."""
    return float(np.mean(list(v.values()))) if isinstance(v, dict) else float(v)


def mean_vaf(driver: DriverResults) -> dict[str, float]:
    """Table 4: ``{model}_{id|val}`` VAF (eq. 14) of all trials together, i.e.
    ``100 (1 - sum_trials sum (d - d_sim)^2 / sum_trials sum d^2)`` over each window."""
    sums: dict[str, list[float]] = {}
    for trial, cols in driver.predictions.items():
        t, d = cols["t"], cols["delta"]
        bj = driver.results.get("box_jenkins", {}).get(trial)
        sims = {"separate": cols.get("separate"), "single": cols.get("single"),
                "box_jenkins": None if bj is None else _bj_simulate(bj, cols)}
        for key, window in (("id", ID_WINDOW), ("val", VAL_WINDOW)):
            mask = (t >= window[0]) & (t < window[1])
            if not mask.any() or t[-1] < window[1] - 1e-9:
                continue
            for model, sim in sims.items():
                if sim is not None:
                    acc = sums.setdefault(f"{model}_{key}", [0.0, 0.0])
                    acc[0] += float(np.sum((d[mask] - sim[mask]) ** 2))
                    acc[1] += float(np.sum(d[mask] ** 2))
    return {k: 100.0 * (1.0 - e / s) for k, (e, s) in sums.items() if s > 0}


def vaf_ratios(drivers) -> dict[str, float]:
    """Mean over drivers and trials of ``VAF_model / VAF_BJ`` on the identification
    window (the paper's 98 % separate, 93 % single)."""
    ratios: dict[str, list[float]] = {"separate": [], "single": []}
    for dr in drivers:
        for e in dr.results["vaf"].values():
            bj = e.get("box_jenkins", {}).get("vaf_id")
            for m, acc in ratios.items():
                if bj and m in e and "vaf_id" in e[m]:
                    acc.append(e[m]["vaf_id"] / bj)
    return {m: float(np.mean(v)) for m, v in ratios.items() if v}


def _bj_simulate(model: dict, cols: dict) -> np.ndarray:
    from jaxdriver.boxjenkins import BoxJenkinsModel

    m = BoxJenkinsModel.from_dict(model)
    inputs = [cols[k] for k in ("f_t", "f_v", "f_w") if np.any(cols[k])]
    return m.simulate(np.stack(inputs, axis=1))


def frequency_responses(driver: DriverResults, trial: str, omega: np.ndarray):
    """``(H_model, H_bj)`` at ``omega`` (rad/s) of the single-input ``trial``: the
    identified driver's closed-loop response from the forcing to ``delta``, estimated
    from its noise-free prediction as ``H1 = P_f,dsim / P_f,f`` (Welch, 20 s Hann
    segments, interpolated to ``omega``), and the Box-Jenkins model's exact
    ``B/F(e^{j omega Ts}) e^{-j omega nk Ts}``."""
    cols = driver.predictions[trial]
    t, f = cols["t"], cols[SINGLE_INPUT[trial]]
    Ts = float(t[1] - t[0])
    fs = 1.0 / Ts
    sim = cols.get("single", cols.get("separate"))
    nper = min(len(t), round(_WELCH_SECONDS / Ts))
    freq, Pff = signal.welch(f, fs=fs, nperseg=nper)
    _, Pfd = signal.csd(f, sim, fs=fs, nperseg=nper)
    w = 2 * np.pi * freq
    H = Pfd / np.where(Pff > 0, Pff, np.inf)
    model = np.interp(omega, w, H.real) + 1j * np.interp(omega, w, H.imag)
    bj = driver.results["box_jenkins"][trial]
    _, Hb = signal.freqz(bj["B"][0], bj["F"][0], worN=omega * Ts)
    return model, Hb * np.exp(-1j * omega * bj["nk"][0] * Ts)


# ----------------------------------------------------------------------------------------
# Figures: each returns a matplotlib Figure.


def vaf_figure(drivers) -> Figure:
    """Fig. 7: VAF per trial of Box-Jenkins, separate and single sets, one row per
    driver, identification and validation windows side by side."""
    fig = Figure(figsize=(12, 2.6 * len(drivers) + 0.6), layout="constrained")
    axes = fig.subplots(len(drivers), 2, squeeze=False, sharey=True)
    # A VAF below zero (a model worse than none on that window) stays visible.
    lowest = min([0.0] + [e[m][k] for dr in drivers for e in dr.results["vaf"].values()
                          for m in MODELS if m in e for k in ("vaf_id", "vaf_val")
                          if e[m].get(k) is not None])
    for row, dr in zip(axes, drivers):
        trials = dr.trials
        x = np.arange(len(trials))
        for ax, key, window in ((row[0], "vaf_id", ID_WINDOW), (row[1], "vaf_val", VAL_WINDOW)):
            drawn = 0
            for j, m in enumerate(MODELS):
                vals = [dr.results["vaf"][n].get(m, {}).get(key, np.nan) for n in trials]
                ax.bar(x + (j - 1) * 0.27, vals, 0.27, color=COLOURS[m], label=MODEL_LABELS[m])
                drawn += int(np.isfinite(vals).sum())
            if not drawn:
                ax.text(0.5, 0.5, "the records end before this window", ha="center",
                        transform=ax.transAxes, color="0.4")
            ax.set_xticks(x, trials)
            ax.set_ylim(0 if lowest >= 0 else lowest - 5, 100)
            ax.axhline(0, color="0.3", lw=0.6)
            ax.set_title(f"{dr.name}: {window[0]:g}-{window[1]:g} s", fontsize=10)
            ax.grid(axis="y", alpha=0.3)
        row[0].set_ylabel("VAF (%)")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside upper right", ncols=3, fontsize=8)
    fig.suptitle("Variance accounted for per trial (cf. paper Fig. 7)")
    return fig


def parameters_figure(drivers) -> Figure:
    """Fig. 8: each parameter per driver with its standard error, the averaged data's
    value (line), the truth where known (red x) and the paper's Table 5 (dotted)."""
    individual = [d for d in drivers if d.name != "averaged"]
    averaged = next((d for d in drivers if d.name == "averaged"), None)
    labels = [lab for lab, _ in parameter_rows(drivers[0].results["params"])]
    cols = 4
    rows = -(-len(labels) // cols)
    fig = Figure(figsize=(12, 2.4 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    x = np.arange(len(individual))
    for ax, label in zip(axes, labels):
        vals = [_label_value(d.results["params"], label) for d in individual]
        ses = [standard_errors(d.results).get(label, 0.0) for d in individual]
        ax.errorbar(x, vals, yerr=ses, fmt="o", color=COLOURS["single"], capsize=3,
                    label="identified (± s.e.)")
        truths = [None if d.truth is None else _label_value(d.truth, label)
                  for d in individual]
        if any(v is not None for v in truths):
            ax.plot(x, [np.nan if v is None else v for v in truths], "x",
                    color=COLOURS["truth"], ms=8, mew=2, label="truth")
        if averaged is not None:
            ax.axhline(_label_value(averaged.results["params"], label), color="tab:green",
                       lw=1.2, label="averaged data")
        ax.axhline(_label_value(TABLE5, label), color="0.4", ls=":", lw=1.2,
                   label="paper Table 5")
        name = label.partition(" (")[0]
        ax.set_title(label, fontsize=10)
        ax.set_ylabel(PARAM_UNITS[name])
        ax.set_xticks(x, [d.name.removeprefix("driver") for d in individual])
        ax.set_xlabel("driver")
        ax.grid(alpha=0.3)
    for ax in axes[len(labels):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.suptitle("Identified parameters (single set) per driver (cf. paper Fig. 8, Table 5)")
    return fig


def noise_figure(drivers) -> Figure:
    """Fig. 9: (a) measured over modelled RMS driver noise per trial (single set);
    (b) ``W`` adjusted per trial by that ratio against ``RMS(delta)``, with the
    signal-to-noise ratio ``RMS(delta)/W`` of a line through the origin."""
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax_a, ax_b = fig.subplots(1, 2)
    xs, ys = [], []
    for k, dr in enumerate(drivers):
        noise = dr.results.get("noise")
        if not noise:
            continue
        trials = sorted(noise, key=_trial_order)
        ratio = [noise[n]["ratio"] for n in trials]
        marker = "s" if dr.name == "averaged" else "o"
        ax_a.plot(np.arange(len(trials)) + 0.08 * (k - len(drivers) / 2), ratio, marker,
                  ls="none", label=dr.name)
        W = _mean_value(dr.results["params"]["W"])
        rms = [noise[n]["delta_rms"] for n in trials]
        adjusted = [W * r for r in ratio]
        ax_b.plot(rms, adjusted, marker, ls="none", label=dr.name)
        xs += rms
        ys += adjusted
        ax_a.set_xticks(np.arange(len(trials)), trials)
    ax_a.axhline(1.0, color="0.4", lw=1)
    ax_a.set_ylabel("measured / modelled RMS noise")
    ax_a.set_xlabel("trial")
    ax_a.set_title("(a) driver noise: experiment against model", fontsize=10)
    if xs:
        xs, ys = np.array(xs), np.array(ys)
        slope = float(xs @ ys / (xs @ xs))
        line = np.linspace(0, xs.max() * 1.05, 2)
        ax_b.plot(line, slope * line, color="0.4", lw=1,
                  label=f"RMS(δ)/W = {1 / slope:.2f}")
    ax_b.set_xlabel("RMS steering angle δ (rad)")
    ax_b.set_ylabel("adjusted W (rad)")
    ax_b.set_title("(b) process noise against steering amplitude", fontsize=10)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Driver noise (cf. paper Fig. 9)")
    return fig


def steering_figure(driver: DriverResults, trials=None) -> Figure:
    """Measured against predicted steering over time for ``trials`` (default: up to
    three, one per kind of forcing), the identification and validation windows shaded."""
    trials = trials or default_trials(driver)
    fig = Figure(figsize=(12, 2.6 * len(trials) + 0.6), layout="constrained")
    axes = fig.subplots(len(trials), 1, squeeze=False)[:, 0]
    for ax, name in zip(axes, trials):
        cols = driver.predictions[name]
        t = cols["t"]
        ax.axvspan(*ID_WINDOW, color="tab:blue", alpha=0.06, label="identification window")
        ax.axvspan(*VAL_WINDOW, color="tab:green", alpha=0.08, label="validation window")
        ax.plot(t, cols["delta"], color=COLOURS["measured"], lw=0.8, label="measured")
        for m in ("single", "separate"):
            if m in cols:
                ax.plot(t, cols[m], color=COLOURS[m], lw=1.1,
                        ls="--" if m == "separate" else "-", label=f"model, {MODEL_LABELS[m]}")
        ax.set_xlim(t[0], t[-1])
        ax.set_ylabel("δ (rad)")
        ax.set_title(f"{driver.name}, trial {name}", fontsize=10)
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(fontsize=7, ncol=5, loc="upper right")
    fig.suptitle("Measured and predicted steering angle")
    return fig


def default_trials(driver: DriverResults) -> list[str]:
    preferred = [n for n in ("A1", "A7", "A10") if n in driver.predictions]
    return preferred or list(driver.predictions)[:3]


def frequency_figure(driver: DriverResults) -> Figure | None:
    """Closed-loop frequency responses, forcing to steering, of the single-input trials:
    the identified driver (estimated from its noise-free prediction) against the
    Box-Jenkins model. None when the driver has no single-input trial."""
    trials = [n for n in SINGLE_INPUT if n in driver.predictions
              and n in driver.results.get("box_jenkins", {})]
    if not trials:
        return None
    omega = np.logspace(np.log10(0.3), 1.0, 120)
    cols = min(3, len(trials))
    rows = -(-len(trials) // cols)
    fig = Figure(figsize=(4.2 * cols, 4.6 * rows + 0.5), layout="constrained")
    axes = fig.subplots(2 * rows, cols, squeeze=False)
    for j, name in enumerate(trials):
        mag, phase = axes[2 * (j // cols), j % cols], axes[2 * (j // cols) + 1, j % cols]
        model, bj = frequency_responses(driver, name, omega)
        for H, m in ((bj, "box_jenkins"), (model, "single")):
            mag.loglog(omega, np.abs(H), color=COLOURS[m],
                       label="Box-Jenkins" if m == "box_jenkins" else "identified model")
            phase.semilogx(omega, np.degrees(np.unwrap(np.angle(H))), color=COLOURS[m])
        f = SINGLE_INPUT[name]
        mag.set_title(f"trial {name}: {f} to δ", fontsize=10)
        mag.set_ylabel(f"|δ/{f}| (rad/{FORCING_UNITS[f]})")
        phase.set_ylabel("phase (deg)")
        phase.set_xlabel("frequency (rad/s)")
        for ax in (mag, phase):
            ax.grid(alpha=0.3, which="both")
    for j in range(len(trials), rows * cols):
        for ax in axes[2 * (j // cols): 2 * (j // cols) + 2, j % cols]:
            ax.set_visible(False)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Closed-loop frequency responses, {driver.name}")
    return fig


def correlation_figure(driver: DriverResults) -> Figure | None:
    """The correlation matrix of the free parameters of the last step that has one
    (step 4 of Table 3 in the paper's procedure)."""
    record = next((r for r in reversed(list(driver.results["steps"].values()))
                   if r.get("correlation")), None)
    if record is None:
        return None
    R = np.array(record["correlation"], dtype=float)
    labels = record["free"]
    fig = Figure(figsize=(7, 6), layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(R, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    for i in range(len(labels)):
        for j in range(len(labels)):
            ax.text(j, i, f"{R[i, j]:.2f}", ha="center", va="center", fontsize=6,
                    color="white" if abs(R[i, j]) > 0.6 else "black")
    fig.colorbar(im, ax=ax, label="correlation")
    step = next(k for k, r in driver.results["steps"].items() if r is record)
    ax.set_title(f"Parameter correlations, {driver.name} (step {step})", fontsize=10)
    return fig


# ----------------------------------------------------------------------------------------
# The report.


def _table_md(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(rows_i) + " |" for rows_i in rows]
    return "\n".join(lines)


def _table_html(header, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(v, digits=3) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}g}"


def _sections(drivers, figures: dict[str, str]) -> list:
    """The report as blocks: ``("h", text)``, ``("p", text)``, ``("table", header,
    rows)``, ``("figure", file, caption)``."""
    blocks = [("h", "jaxdriver identification report")]
    n_ind = sum(d.name != "averaged" for d in drivers)
    blocks.append(("p", (
        f"Nash & Cole's driver model (optimal control and Kalman filtering through vision, "
        f"canals and otoliths, delays and neuromuscular dynamics) was identified from the "
        f"measured steering of {n_ind} driver(s)"
        + (" and of their averaged data" if n_ind < len(drivers) else "")
        + f". Each driver's eleven parameters were found by the procedure of the paper's "
        f"§4.2 (Table 3): a CMA-ES search and Levenberg-Marquardt refinement per step, "
        f"on the prediction error weighted by each trial's Box-Jenkins noise model (eq. 13) "
        f"over the identification window {ID_WINDOW[0]:g}-{ID_WINDOW[1]:g} s. The "
        f"validation window {VAL_WINDOW[0]:g}-{VAL_WINDOW[1]:g} s was not used in fitting. "
        f"The Box-Jenkins fit (order 5 per input) is the linear upper bound; 'separate' "
        f"sets are refitted per trial (T_p, T_t, W held), the 'single' set fits all "
        f"trials at once.")))
    ratios = vaf_ratios(drivers)
    if ratios:
        blocks.append(("p", (
            "On the identification window the VAF of the separate sets is on average "
            f"{100 * ratios.get('separate', np.nan):.1f} % of the Box-Jenkins bound and "
            f"that of the single set {100 * ratios.get('single', np.nan):.1f} % (paper: "
            "98 % and 93 % for its five human drivers).")))
    header = ["driver", "BJ (a)", "BJ (b)", "separate (a)", "separate (b)", "single (a)",
              "single (b)"]
    rows = []
    for d in drivers:
        m = mean_vaf(d)
        rows.append([d.name] + [_fmt(m.get(f"{k}_{w}"), 3) for k in MODELS
                                for w in ("id", "val")])
    blocks += [("h2", "Variance accounted for (Table 4)"),
               ("p", (f"VAF (%) of all trials together, (a) {ID_WINDOW[0]:g}-{ID_WINDOW[1]:g} s "
                      f"(identification) and (b) {VAL_WINDOW[0]:g}-{VAL_WINDOW[1]:g} s "
                      "(validation). A model that fits noise scores lower on (b) than on "
                      "(a).")),
               ("table", header, rows),
               ("p", "The paper's Table 4, for comparison (human drivers, not these):"),
               ("table", header, [[k, *(f"{v:.1f}" for v in vals)]
                                  for k, vals in PAPER_TABLE4.items()])]
    if "vaf" in figures:
        blocks.append(("figure", figures["vaf"], "VAF per trial (cf. paper Fig. 7)."))
    labels = [lab for lab, _ in parameter_rows(drivers[0].results["params"])]
    header = ["parameter", "unit"] + [d.name for d in drivers] + ["paper Table 5"]
    rows = []
    for lab in labels:
        row = [lab, PARAM_UNITS[lab.partition(" (")[0]]]
        for d in drivers:
            v = _label_value(d.results["params"], lab)
            se = standard_errors(d.results).get(lab)
            cell = _fmt(v) + ("" if se is None else f" ± {_fmt(se, 2)}")
            if d.truth is not None:
                cell += f" (true {_fmt(_label_value(d.truth, lab))})"
            row.append(cell)
        rows.append(row + [_fmt(_label_value(TABLE5, lab))])
    blocks += [("h2", "Identified parameters (Table 5)"),
               ("p", ("The single set of each driver, ± its approximate standard error "
                      "(Gauss-Newton, from the final Jacobian), and the true value where "
                      "the data are synthetic.")),
               ("table", header, rows)]
    if "parameters" in figures:
        blocks.append(("figure", figures["parameters"],
                       "Identified parameters per driver (cf. paper Fig. 8)."))
    noise_rows = [[d.name, _fmt(d.results.get("noise_ratio")),
                   _fmt(_mean_value(d.results["params"]["W"]))] for d in drivers]
    blocks += [("h2", "Driver noise (Fig. 9)"),
               ("p", ("Step 1 scales W by the ratio of the measured RMS(d_exp - d_sim) to "
                      "the modelled noise RMS; the figure shows the ratio per trial of the "
                      "final single set, and W adjusted per trial against the RMS steering "
                      "angle (the paper found RMS(δ)/W ≈ 0.57).")),
               ("table", ["driver", "noise ratio (step 1)", "W (rad)"], noise_rows)]
    if "noise" in figures:
        blocks.append(("figure", figures["noise"], "Driver noise (cf. paper Fig. 9)."))
    for key, caption in (("steering", "Measured and predicted steering."),
                         ("frequency", ("Closed-loop frequency responses against the "
                                        "Box-Jenkins models.")),
                         ("correlation", "Correlation of the identified parameters.")):
        if key in figures:
            blocks += [("h2", caption.rstrip(".")), ("figure", figures[key], caption)]
    rows = []
    for d in drivers:
        for n, e in d.results["vaf"].items():
            rows.append([d.name, n] + [_fmt(e.get(m, {}).get(k), 3) for m in MODELS
                                       for k in ("vaf_id", "vaf_val")])
    blocks += [("h2", "VAF per trial (Fig. 7's numbers)"),
               ("table", ["driver", "trial"] + header[1:], rows),
               ("p", f"Written by jaxdriver report on {datetime.date.today().isoformat()}.")]
    return blocks


def _render_md(blocks) -> str:
    out = []
    for b in blocks:
        if b[0] == "h":
            out.append(f"# {b[1]}")
        elif b[0] == "h2":
            out.append(f"## {b[1]}")
        elif b[0] == "p":
            out.append(b[1])
        elif b[0] == "table":
            out.append(_table_md(b[1], b[2]))
        else:
            out.append(f"![{b[2]}]({b[1]})")
    return "\n\n".join(out) + "\n"


def _render_html(blocks, folder: Path) -> str:
    body = []
    for b in blocks:
        if b[0] in ("h", "h2"):
            tag = "h1" if b[0] == "h" else "h2"
            body.append(f"<{tag}>{html.escape(b[1])}</{tag}>")
        elif b[0] == "p":
            body.append(f"<p>{html.escape(b[1])}</p>")
        elif b[0] == "table":
            body.append(_table_html(b[1], b[2]))
        else:
            data = base64.b64encode((folder / b[1]).read_bytes()).decode()
            body.append(f'<figure><img src="data:image/png;base64,{data}" '
                        f'alt="{html.escape(b[2])}"><figcaption>{html.escape(b[2])}'
                        "</figcaption></figure>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45}"
             "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
             "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}"
             "img{max-width:100%}figcaption{color:#555;font-size:90%}")
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>jaxdriver report"
            f"</title><style>{style}</style></head><body>{''.join(body)}</body></html>\n")


def draw_figures(drivers) -> dict[str, Figure]:
    """Every figure of the report: name -> Figure (the per-driver ones of the first
    individual driver)."""
    first = next((d for d in drivers if d.name != "averaged"), drivers[0])
    figs = {"vaf": vaf_figure(drivers), "parameters": parameters_figure(drivers),
            "noise": noise_figure(drivers), "steering": steering_figure(first),
            "frequency": frequency_figure(first), "correlation": correlation_figure(first)}
    return {k: f for k, f in figs.items() if f is not None}


def write_report(directory, out=None) -> Path:
    """Draw the figures (``<name>.png`` and ``.pdf``) and write ``report.md`` and
    ``report.html`` into ``out`` (default ``directory / "report"``); returns ``out``."""
    drivers = load_results(directory)
    out = Path(directory) / "report" if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, fig in draw_figures(drivers).items():
        for ext in ("png", "pdf"):
            tmp = out / f".{name}.{ext}.tmp"
            fig.savefig(tmp, format=ext, dpi=110)
            tmp.replace(out / f"{name}.{ext}")
        files[name] = f"{name}.png"
    blocks = _sections(drivers, files)
    io.write_files(out, {"report.md": _render_md(blocks),
                         "report.html": _render_html(blocks, out),
                         "summary.json": io.json_text(summary(drivers))})
    return out


def summary(drivers) -> dict:
    """The report's numbers: per driver its Table 4 row and parameters (with standard
    errors and truth), and the VAF ratios to the bound."""
    return {"vaf_ratio_to_box_jenkins": vaf_ratios(drivers),
            "drivers": {d.name: {"mean_vaf": mean_vaf(d),
                                 "params": dict(parameter_rows(d.results["params"])),
                                 "standard_errors": standard_errors(d.results),
                                 "truth": None if d.truth is None
                                 else dict(parameter_rows(d.truth))}
                        for d in drivers}}


