"""The command line: a small generate + simulate round trip, Box-Jenkins, the
identification, the demo and its report, and every bad-input case giving one line
naming the file, exit status 2 and nothing written."""

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxdriver.cli import compilation_cache_dir, main
from jaxdriver.experiment import SYNTHETIC_DRIVERS, TABLE5
from jaxdriver.io import load_params
from jaxdriver.metrics import ID_WINDOW, VAL_WINDOW, vaf, window_mask


@pytest.fixture(scope="module")
def experiment_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp") / "exp"
    assert main(["generate", str(out), "--trials", "A10", "--duration", "3", "--seed", "1"]) == 0
    return out


@pytest.fixture
def params_file(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(TABLE5))
    return path


def test_generate_writes_an_experiment_directory(experiment_dir):
    meta = json.loads((experiment_dir / "experiment.json").read_text())
    assert meta["Ts"] == 0.01
    assert meta["trials"]["A10"] == {"file": "A10.csv", "vehicle": "slow", "preview": False,
                                     "W_t": 0.0, "W_v": 1.58, "W_w": 0.0}
    data = np.genfromtxt(experiment_dir / "A10.csv", delimiter=",", names=True)
    assert data.dtype.names == ("t", "f_t", "f_v", "f_w", "f_v_dot", "delta")
    assert len(data) == 300 and np.all(data["f_t"] == 0) and np.std(data["delta"]) > 0


def test_simulate_round_trip(experiment_dir, params_file, tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", str(experiment_dir), "--params", str(params_file),
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    data = np.genfromtxt(out / "A10.csv", delimiter=",", names=True)
    assert data.dtype.names == ("t", "delta_sim") and len(data) == 300
    # Noise-free prediction of noisy synthetic data: most, not all, of the variance.
    assert 20 < summary["trials"]["A10"]["vaf"] < 100
    assert "A10" in capsys.readouterr().out


def test_noise_free_generation_is_reproduced_by_simulate(tmp_path, params_file):
    """Generated trial by trial, simulated as one group of two vehicles (A10 slow, A3
    fast: the same structure), each with its own parameters and command response."""
    params = json.loads(params_file.read_text())
    params["q_delta"] = {"fast": 0.3, "slow": 0.05}  # the vehicles' own values differ
    params["w_nm"] = {"fast": 12.0, "slow": 9.0}
    params_file.write_text(json.dumps(params))
    exp = tmp_path / "clean"
    assert main(["generate", str(exp), "--trials", "A10,A3", "--duration", "3",
                 "--no-noise", "--params", str(params_file)]) == 0
    assert main(["simulate", str(exp), "--params", str(params_file), "--out",
                 str(tmp_path / "s")]) == 0
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["trials"]["A10"]["vaf"] > 100 - 1e-9
    assert summary["trials"]["A3"]["vaf"] > 100 - 1e-9


def copy_experiment(src, dst):
    shutil.copytree(src, dst)
    return dst


def edit_csv(path, fn):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


def set_json(path, fn):
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


def break_param(key, value):
    def fn(tmp_path, exp, params):
        set_json(params, lambda p: p.__setitem__(key, value))
        return exp, params
    return fn


CASES = {
    "missing experiment file": (lambda t, e, p: ((e / "experiment.json").unlink(), (e, p))[1],
                                "experiment.json: file not found"),
    "missing trial file": (lambda t, e, p: ((e / "A10.csv").unlink(), (e, p))[1],
                           "A10.csv: file not found"),
    "missing column": (lambda t, e, p: (edit_csv(e / "A10.csv", lambda ls: [
        ",".join(x.split(",")[:3]) for x in ls]), (e, p))[1], "A10.csv: missing column(s) f_w"),
    "nan": (lambda t, e, p: (edit_csv(e / "A10.csv", lambda ls: ls[:5] + [
        ls[5].replace(ls[5].split(",")[2], "nan", 1)] + ls[6:]), (e, p))[1],
            "A10.csv: line 6, column f_v: nan (NaN or inf)"),
    "inf": (lambda t, e, p: (edit_csv(e / "A10.csv", lambda ls: ls[:7] + [
        ls[7].replace(ls[7].split(",")[2], "inf", 1)] + ls[8:]), (e, p))[1],
            "A10.csv: line 8, column f_v: inf (NaN or inf)"),
    "non-uniform time": (lambda t, e, p: (edit_csv(e / "A10.csv", lambda ls: ls[:10] + [
        "0.0915" + ls[10][ls[10].index(","):]] + ls[11:]), (e, p))[1],
                         "A10.csv: time is not uniform at Ts=0.01"),
    "unknown vehicle": (lambda t, e, p: (set_json(e / "experiment.json", lambda m: m["trials"][
        "A10"].__setitem__("vehicle", "tractor")), (e, p))[1],
                        "experiment.json: trial A10: unknown vehicle 'tractor'"),
    "malformed experiment json": (lambda t, e, p: ((e / "experiment.json").write_text(
        '{"Ts": 0.01,'), (e, p))[1], "experiment.json: malformed JSON"),
    "malformed params json": (lambda t, e, p: (p.write_text("{oops"), (e, p))[1],
                              "p.json: malformed JSON"),
    "parameter out of range": (break_param("z_nm", -0.5),
                               "p.json: parameter z_nm=-0.5 is outside its physical range"),
    "per-vehicle value out of range": (break_param("q_delta", {"fast": 0.1, "slow": -1}),
                                       "p.json: parameter q_delta (slow)=-1 is outside"),
    "missing parameter": (lambda t, e, p: (set_json(p, lambda d: d.pop("W")), (e, p))[1],
                          "p.json: missing parameter(s) W"),
    "parameter not a number": (break_param("V_a", "big"),
                               "p.json: parameter V_a must be a finite number"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_clear_line(case, experiment_dir, params_file, tmp_path, capsys):
    exp = copy_experiment(experiment_dir, tmp_path / "exp")
    breaker, expected = CASES[case]
    exp, params = breaker(tmp_path, exp, params_file)
    out = tmp_path / "out"
    code = main(["simulate", str(exp), "--params", str(params), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and expected in err[0] and "Traceback" not in err[0], err
    assert not out.exists()


def test_unknown_trial_and_bad_duration_for_generate(tmp_path, capsys):
    assert main(["generate", str(tmp_path / "g"), "--trials", "A99"]) == 2
    assert "unknown trial(s) A99" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()
    with pytest.raises(SystemExit) as e:
        main(["generate", str(tmp_path / "g"), "--duration", "-1"])
    assert e.value.code == 2


def test_exit_status_from_the_console_script(tmp_path):
    missing = tmp_path / "nothing"
    r = subprocess.run([sys.executable, "-m", "jaxdriver.cli", "simulate", str(missing),
                        "--params", str(missing / "p.json"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == f"jaxdriver: error: {missing}: not a directory"
    assert not Path(tmp_path / "o").exists()


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    """A9 (slow vehicle with preview; Table 5's target shift T_t = 0.55 s makes the
    driver steer well ahead of the target): generated with and without driver noise
    (same forcing), and its Box-Jenkins fit."""
    out = tmp_path_factory.mktemp("bj")
    for sub, noise in (("experiment", "--noise"), ("clean", "--no-noise")):
        assert main(["generate", str(out / sub), "--trials", "A9", noise]) == 0
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["bj", str(out / "experiment"), "--out", str(out / "boxjenkins")]) == 0
    return out


def test_bj_writes_models_and_a_summary(demo_dir, params_file, tmp_path, capsys):
    experiment = demo_dir / "experiment"
    out = tmp_path / "bj"
    assert main(["bj", str(experiment), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary == json.loads((demo_dir / "boxjenkins" / "summary.json").read_text())
    entry = summary["trials"]["A9"]
    assert entry["inputs"] == ["f_t"]  # A9 has no lateral or yaw forcing
    assert entry["nk"][0] < 0  # a lead: the previewed target is anticipated
    # The linear bound reaches the noise-free true model's VAF on the window it is fitted
    # on, and generalises to the validation window. Only loosely there: on this one
    # 120 s trial the BJ loss is nearly flat in the lead, and a change of the data at
    # rounding level (5e-14) once moved the search from a 1.37 s to a 0.85 s lead, at a
    # 0.07 % higher loss, and the validation VAF from 36 to 28 (true model: 41).
    data = np.genfromtxt(experiment / "A9.csv", delimiter=",", names=True)
    sim = np.genfromtxt(demo_dir / "clean" / "A9.csv", delimiter=",", names=True)["delta"]
    for key, window, slack in (("vaf_id", ID_WINDOW, 1.0), ("vaf_val", VAL_WINDOW, 15.0)):
        mask = window_mask(data["t"], window)
        assert entry[key] > vaf(data["delta"][mask], sim[mask]) - slack, key
    model = json.loads((out / "A9.json").read_text())
    assert set(model) >= {"B", "F", "C", "D", "nk", "noise_variance"}
    assert model["nk"] == entry["nk"] and len(model["F"][0]) == 6  # order 5, monic
    printed = capsys.readouterr().out
    assert "A9" in printed


def test_bj_without_measured_steering_is_one_clear_line(demo_dir, tmp_path, capsys):
    exp = copy_experiment(demo_dir / "experiment", tmp_path / "exp")
    edit_csv(exp / "A9.csv", lambda ls: [",".join(x.split(",")[:5]) for x in ls])
    out = tmp_path / "bj"
    assert main(["bj", str(exp), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trial A9 has no measured 'delta' column" in err[0], err
    assert not out.exists()


def test_compilation_cache_location():
    home = Path.home() / ".cache" / "jaxdriver"
    assert compilation_cache_dir({}) == home
    assert compilation_cache_dir({"XDG_CACHE_HOME": "/x"}) == Path("/x/jaxdriver")
    assert compilation_cache_dir({"JAXDRIVER_CACHE_DIR": "/y", "XDG_CACHE_HOME": "/x"}) == Path("/y")
    assert compilation_cache_dir({"JAXDRIVER_CACHE_DIR": ""}) is None  # off
    assert compilation_cache_dir({"JAX_COMPILATION_CACHE_DIR": "/z"}) is None  # JAX's own


def test_command_keeps_compiled_programs_on_disk(tmp_path):
    cache = tmp_path / "cache"
    env = dict(os.environ, JAXDRIVER_CACHE_DIR=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = subprocess.run([sys.executable, "-m", "jaxdriver.cli", "generate", str(tmp_path / "e"),
                          "--trials", "A3", "--duration", "1", "--no-noise"],
                         check=False, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "Error" not in run.stderr, run.stderr  # JAX only warns when the cache fails
    assert any(f.name.startswith("jit_") for f in cache.iterdir())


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


def test_identify_bad_input_writes_nothing(driver_experiment, experiment_dir, tmp_path,
                                           capsys):
    exp = copy_experiment(driver_experiment, tmp_path / "exp")
    edit_csv(exp / "A3.csv", lambda ls: [",".join(x.split(",")[:5]) for x in ls])
    out = tmp_path / "id"
    assert main(["identify", str(exp), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trial A3 has no measured 'delta' column" in err[0], err
    assert not out.exists()
    assert main(["identify", str(experiment_dir), "--out", str(out)]) == 2  # 3 s trials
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
