"""The identification, the demo and the report on the command line, on two short
trials of one trial kind (one compiled program for every step, shared by the tests)."""

import contextlib
import io
import json
import shutil

import numpy as np
import pytest
from helpers import copy_experiment, edit_csv

from jaxdriver.cli import main
from jaxdriver.experiment import SYNTHETIC_DRIVERS
from jaxdriver.io import load_params

# The identification tests run the lean program, as the quick demo does: one compile
# serves them all (test_identify.py covers the fast one).


@pytest.fixture(scope="module")
def driver_experiment(tmp_path_factory):
    """Synthetic driver 2 on the two f_v-only trials (one trial kind, one compiled
    program for every step), 92 s at Ts = 0.05 s: the identification window fits."""
    out = tmp_path_factory.mktemp("id") / "driver2"
    assert main(["generate", str(out), "--driver", "2", "--trials", "A3,A10", "--duration",
                 "92", "--Ts", "0.05", "--seed", "4"]) == 0
    return out


def test_identify_writes_parameters_results_and_resumes(driver_experiment, tmp_path, capsys):
    out = tmp_path / "id"
    cmd = ["identify", str(driver_experiment), "--out", str(out), "--population", "4",
           "--generations", "2", "--max-iter", "3", "--strategy", "lean"]
    assert main(cmd) == 0
    printed = capsys.readouterr()
    assert "driver2   A3  VAF" in printed.out
    assert "step 1: generation 2/2" in printed.err and "step 1: refinement iteration" in printed.err
    table = load_params(out / "params.json")
    assert (out / "driver2" / "params.json").read_text() == (out / "params.json").read_text()
    results = json.loads((out / "driver2" / "results.json").read_text())
    assert set(results["steps"]) == {"1", "2", "4"}  # step 3 needs a preview trial
    assert results["noise_ratio"] > 0 and results["steps"]["1"]["W_before"] > 0
    assert set(results["separate"]) == {"A3", "A10"}
    for name in ("A3", "A10"):
        row = results["vaf"][name]
        assert set(row) == {"box_jenkins", "separate", "single"}
        # Noisy data at a coarse Ts: the linear bound itself explains little; the
        # single set comes within a few points of it.
        assert row["single"]["vaf_id"] > row["box_jenkins"]["vaf_id"] - 5
    # The parameter file reproduces the single set's fit.
    assert main(["simulate", str(driver_experiment), "--params", str(out / "params.json"),
                 "--out", str(tmp_path / "sim")]) == 0
    sim = json.loads((tmp_path / "sim" / "summary.json").read_text())["trials"]
    for name in ("A3", "A10"):
        assert abs(sim[name]["vaf_id"] - results["vaf"][name]["single"]["vaf_id"]) < 1e-6
    assert table["q_delta"]["fast"] != 0.13  # moved from the start (Table 5)
    capsys.readouterr()
    # A second run refuses to overwrite the checkpoints; --resume reuses every stage.
    assert main(cmd) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pass --resume" in err[0], err
    before = (out / "params.json").read_text()
    assert main(cmd + ["--resume"]) == 0
    assert "finished before, reused" in capsys.readouterr().err
    assert (out / "params.json").read_text() == before


def test_reidentify_from_a_start_by_gradients_alone(driver_experiment, tmp_path, capsys):
    """``--start`` and ``--refine-only``: one refinement of every parameter but W over
    all trials, from a start 10 % off the truth; it lowers the cost it starts from."""
    truth = SYNTHETIC_DRIVERS[1]
    start = {k: ({u: x * 1.1 for u, x in v.items()} if isinstance(v, dict) else v * 1.1)
             for k, v in truth.items()}
    (tmp_path / "start.json").write_text(json.dumps({**start, "W": truth["W"]}))
    out = tmp_path / "re"
    assert main(["identify", str(driver_experiment), "--out", str(out), "--start",
                 str(tmp_path / "start.json"), "--refine-only", "--max-iter", "4",
                 "--strategy", "lean"]) == 0
    results = json.loads((out / "driver2" / "results.json").read_text())
    assert set(results["steps"]) == {"all"} and results["noise_ratio"] is None
    step = results["steps"]["all"]
    assert "search" not in step and step["cost"] < step["start_cost"]
    assert load_params(out / "params.json")["W"] == truth["W"]  # held


def test_identify_bad_input_writes_nothing(driver_experiment, tmp_path, capsys):
    exp = copy_experiment(driver_experiment, tmp_path / "exp")
    edit_csv(exp / "A3.csv", lambda ls: [",".join(x.split(",")[:5]) for x in ls])
    out = tmp_path / "id"
    assert main(["identify", str(exp), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trial A3 has no measured 'delta' column" in err[0], err
    assert not out.exists()
    short = copy_experiment(driver_experiment, tmp_path / "short")
    for name in ("A3", "A10"):
        edit_csv(short / f"{name}.csv", lambda ls: ls[:61])  # 3 s
    assert main(["identify", str(short), "--out", str(out)]) == 2
    assert "must cover the identification window" in capsys.readouterr().err
    assert not out.exists()


def test_identify_several_drivers_and_their_averaged_data(driver_experiment, tmp_path):
    """Two drivers on the same forcing: each identified, then their steering averaged
    trial by trial and identified with W held at the mean of theirs."""
    other = tmp_path / "driver3"
    assert main(["generate", str(other), "--driver", "3", "--trials", "A3,A10", "--duration",
                 "92", "--Ts", "0.05", "--seed", "4"]) == 0
    out = tmp_path / "id"
    assert main(["identify", str(driver_experiment), str(other), "--out", str(out),
                 "--refine-only", "--max-iter", "2", "--strategy", "lean"]) == 0
    W = [load_params(out / d / "params.json")["W"] for d in ("driver2", "driver3")]
    averaged = json.loads((out / "averaged" / "results.json").read_text())
    assert averaged["W_fixed"] == pytest.approx(np.mean(W), rel=1e-12)
    assert load_params(out / "averaged" / "params.json")["W"] == averaged["W_fixed"]
    assert not (out / "params.json").exists()  # only with a single experiment
    # Other forcing cannot be averaged: one line, nothing written.
    third = tmp_path / "driver4"
    assert main(["generate", str(third), "--driver", "4", "--trials", "A3,A10", "--duration",
                 "92", "--Ts", "0.05", "--seed", "5"]) == 0
    assert main(["identify", str(driver_experiment), str(third), "--out",
                 str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------------------
# The demo and the report: the quick demo's code path on two short trials.

DEMO_REDUCED = ["--quick", "--trials", "A3,A10", "--duration", "92", "--Ts", "0.05",
                "--population", "4", "--generations", "2", "--max-iter", "3"]


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["demo", "--out", str(out), *DEMO_REDUCED]) == 0
    (out / "printed.txt").write_text(printed.getvalue())
    return out


def test_demo_identifies_and_reports(quick_demo):
    printed = (quick_demo / "printed.txt").read_text()
    assert "VAF (%) of all trials" in printed and "  driver2  " in printed
    assert "q_delta (fast)" in printed and "Table 5" in printed
    results = quick_demo / "results"
    assert load_params(results / "truth" / "driver2.json") == SYNTHETIC_DRIVERS[1]
    assert (quick_demo / "data" / "driver2" / "A10.csv").exists()
    res = json.loads((results / "driver2" / "results.json").read_text())
    assert set(res["steps"]) == {"1", "2", "4"} and set(res["noise"]) == {"A3", "A10"}
    assert set(res["box_jenkins"]) == {"A3", "A10"}
    report = results / "report"
    for name in ("vaf", "parameters", "noise", "steering", "frequency", "correlation"):
        for ext in ("png", "pdf"):
            assert (report / f"{name}.{ext}").stat().st_size > 5000, (name, ext)
    md = (report / "report.md").read_text()
    assert "## Variance accounted for (Table 4)" in md and "![" in md and "driver2" in md
    html_text = (report / "report.html").read_text()
    assert html_text.count("<img src=\"data:image/png;base64,") == 6


def test_report_figures_draw_what_they_say(quick_demo):
    from jaxdriver.report import draw_figures, load_results, mean_vaf

    drivers = load_results(quick_demo / "results")
    assert [d.name for d in drivers] == ["driver2"]
    figs = draw_figures(drivers)
    ax_id, ax_val = figs["vaf"].axes
    assert len(ax_id.patches) == 2 * 3 and ax_id.get_ylabel() == "VAF (%)"
    heights = sorted(p.get_height() for p in ax_id.patches)
    assert heights[0] > 10  # bars at the trials' VAFs, not empty
    assert any("before this window" in t.get_text() for t in ax_val.texts)  # 92 s records
    visible = [ax for ax in figs["parameters"].axes if ax.get_visible()]
    assert len(visible) == 12  # Table 5's parameters, T_t (fast) held at 0 left out
    for ax in visible:
        assert ax.get_ylabel() and len(ax.lines) >= 3  # identified, truth, Table 5
    a, b = figs["noise"].axes
    assert a.get_ylabel() == "measured / modelled RMS noise" and len(a.lines) >= 2
    assert b.get_xlabel() == "RMS steering angle δ (rad)"
    (ax,) = figs["steering"].axes
    assert ax.get_xlabel() == "time (s)" and len(ax.lines) == 3  # measured, two sets
    freq = figs["frequency"].axes
    assert len(freq) == 4 and all(len(ax.lines) == 2 for ax in freq)  # A3, A10: |H|, phase
    assert freq[2].get_xlabel() == "frequency (rad/s)"
    corr = figs["correlation"].axes[0].images[0].get_array()
    assert corr.shape == (9, 9) and np.allclose(np.diag(corr), 1.0)
    # The Table 4 row is the VAF of all trials together: between the trials' VAFs.
    m = mean_vaf(drivers[0])
    per_trial = [json.loads((quick_demo / "results" / "driver2" / "results.json").read_text())
                 ["vaf"][n]["single"]["vaf_id"] for n in ("A3", "A10")]
    assert min(per_trial) - 1e-9 <= m["single_id"] <= max(per_trial) + 1e-9


def _without_seconds(obj):
    if isinstance(obj, dict):
        return {k: _without_seconds(v) for k, v in obj.items() if k != "seconds"}
    return obj


def test_demo_resumes_a_killed_run_with_the_same_numbers(quick_demo, tmp_path, capsys):
    out = tmp_path / "demo"
    shutil.copytree(quick_demo, out)
    capsys.readouterr()
    assert main(["demo", "--out", str(out), *DEMO_REDUCED]) == 2  # no --resume
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pass --resume" in err[0], err
    before = json.loads((out / "results" / "driver2" / "results.json").read_text())
    # Killed during the last separate set: its checkpoint, the results and the report
    # were not written yet.
    ddir = out / "results" / "driver2"
    for path in (ddir / "results.json", ddir / "predictions.npz",
                 ddir / "checkpoint" / "separate_A10.json"):
        path.unlink()
    shutil.rmtree(out / "results" / "report")
    assert main(["demo", "--out", str(out), *DEMO_REDUCED, "--resume"]) == 0
    err = capsys.readouterr().err
    assert "driver2 data: finished before, reused" in err
    assert "step 1: finished before, reused" in err and "step A10: refinement" in err
    assert "step A3: refinement" not in err  # its separate set was finished
    after = json.loads((ddir / "results.json").read_text())
    for key in ("params", "separate", "vaf", "noise", "noise_ratio", "steps"):
        assert _without_seconds(after[key]) == _without_seconds(before[key]), key
    assert (out / "results" / "report" / "report.html").exists()


def test_report_command_and_its_bad_input(quick_demo, tmp_path, capsys):
    assert main(["report", str(quick_demo / "results"), "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "vaf.png").exists() and (tmp_path / "r" / "report.md").exists()
    capsys.readouterr()
    assert main(["report", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err.strip() == f"jaxdriver: error: {tmp_path / 'none'}: not a folder"
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "no <driver>/results.json" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(quick_demo / "results" / "driver2", bad / "driver2")
    (bad / "driver2" / "predictions.npz").write_text("not a zip")
    assert main(["report", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "predictions.npz: not a predictions file" in err[0], err
    assert not (bad / "report").exists()
