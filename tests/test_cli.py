"""The command line: a small generate + simulate round trip, Box-Jenkins, and every
bad-input case giving one line naming the file, exit status 2 and nothing written
(the identification, the demo and the report: test_study.py)."""

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import copy_experiment, edit_csv

from jaxdriver.cli import _averaged, compilation_cache_dir, demo_data, main
from jaxdriver.experiment import SYNTHETIC_DRIVERS, TABLE5
from jaxdriver.io import load_experiment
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


def test_demo_drivers_share_the_forcing_and_not_the_noise(tmp_path, experiment_dir):
    """The demo's experiments (``demo_data``) drive one forcing, so the averaged data
    can be formed; each driver has its own noise. ``--noise-seed`` equal to ``--seed``
    is the default."""
    names = demo_data(tmp_path / "data", tmp_path / "truth", (1, 2), seed=1, trials="A10",
                      duration=3.0, Ts=0.01, resume=False)
    exps = {n: load_experiment(tmp_path / "data" / n) for n in names}
    a, b = (exps[n].trials["A10"] for n in names)
    for k in ("f_t", "f_v", "f_w", "f_v_dot"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert np.abs(a.delta - b.delta).max() > 1e-3
    averaged = _averaged({n: (tmp_path / "data" / n, e) for n, e in exps.items()})
    np.testing.assert_allclose(averaged.trials["A10"].delta, (a.delta + b.delta) / 2)
    assert json.loads((tmp_path / "truth" / "driver2.json").read_text()) == \
        SYNTHETIC_DRIVERS[1]
    # Driver 1's noise from seed + 1; the same noise seed as the forcing reproduces the
    # plain experiment (seed 1, Table 5 = driver 1).
    again = tmp_path / "again"
    assert main(["generate", str(again), "--trials", "A10", "--duration", "3", "--seed", "1",
                 "--noise-seed", "1"]) == 0
    np.testing.assert_array_equal(load_experiment(again).trials["A10"].delta,
                                  load_experiment(experiment_dir).trials["A10"].delta)
    assert np.abs(a.delta - load_experiment(again).trials["A10"].delta).max() > 1e-3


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
    (same forcing) at Ts = 0.02 s (a preview register half as long as at 0.01 s), and
    its Box-Jenkins fit."""
    out = tmp_path_factory.mktemp("bj")
    for sub, noise in (("experiment", "--noise"), ("clean", "--no-noise")):
        assert main(["generate", str(out / sub), "--trials", "A9", "--Ts", "0.02", noise]) == 0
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
