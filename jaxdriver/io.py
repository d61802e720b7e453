"""File formats: experiment directories, parameter files, result files.

Every problem with an input raises :class:`InputError` whose message names the file
and the problem in one line; writers build everything in memory first and replace
files atomically, so a failure leaves nothing half-written.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from jaxdriver.experiment import (
    PARAM_NAMES,
    PHYSICAL_RANGE,
    VEHICLES,
    Experiment,
    TrialData,
    TrialSpec,
    Vehicle,
    params_for_vehicle,
)
from jaxdriver.forcing import central_difference

EXPERIMENT_FILE = "experiment.json"
REQUIRED_COLUMNS = ("t", "f_t", "f_v", "f_w")
OPTIONAL_COLUMNS = ("delta", "f_v_dot")
VEHICLE_FIELDS = ("m", "l_f", "l_r", "C_f", "C_r", "I", "G", "U")
TIME_RTOL = 1e-6  # relative tolerance on the sampling grid


class InputError(Exception):
    """A problem with an input file; the message is one line naming the file."""


def _fail(path, problem: str):
    raise InputError(f"{path}: {problem}")


def read_json(path: Path):
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        _fail(path, "file not found")
    except OSError as e:
        _fail(path, f"cannot read ({e.strerror})")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        _fail(path, f"malformed JSON ({e.msg} at line {e.lineno}, column {e.colno})")


def _number(path, where: str, value, *, minimum=None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(path, f"{where} must be a finite number, got {value!r}")
    if minimum is not None and value < minimum:
        _fail(path, f"{where} must be >= {minimum}, got {value!r}")
    return float(value)


def _vehicle(path, trial: str, value) -> tuple[Vehicle, str]:
    if isinstance(value, str):
        if value not in VEHICLES:
            _fail(path, f"trial {trial}: unknown vehicle {value!r} (known: "
                        f"{', '.join(VEHICLES)}, or an object with {', '.join(VEHICLE_FIELDS)})")
        return VEHICLES[value], value
    if not isinstance(value, dict):
        _fail(path, f"trial {trial}: vehicle must be a name or an object")
    missing = [f for f in VEHICLE_FIELDS if f not in value]
    if missing:
        _fail(path, f"trial {trial}: vehicle lacks {', '.join(missing)}")
    fields = {f: _number(path, f"trial {trial} vehicle {f}", value[f]) for f in VEHICLE_FIELDS}
    try:
        veh = Vehicle(**fields)
    except ValueError as e:
        _fail(path, f"trial {trial}: {e}")
    name = value.get("name", trial)
    if not isinstance(name, str):
        _fail(path, f"trial {trial}: vehicle name must be a string")
    return veh, name


def _read_csv(path: Path, Ts: float) -> dict[str, np.ndarray]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        _fail(path, "file not found")
    except OSError as e:
        _fail(path, f"cannot read ({e.strerror})")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        _fail(path, "empty file")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        _fail(path, f"missing column(s) {', '.join(missing)} (header: {', '.join(header)})")
    data = [r for r in rows[1:] if any(c.strip() for c in r)]
    if len(data) < 2:
        _fail(path, "fewer than two samples")
    wanted = [c for c in REQUIRED_COLUMNS + OPTIONAL_COLUMNS if c in header]
    cols = {c: header.index(c) for c in wanted}
    values = np.empty((len(data), len(wanted)))
    for i, r in enumerate(data, start=2):
        if len(r) != len(header):
            _fail(path, f"line {i} has {len(r)} fields, the header has {len(header)}")
        for j, c in enumerate(wanted):
            try:
                values[i - 2, j] = float(r[cols[c]])
            except ValueError:
                _fail(path, f"line {i}, column {c}: not a number ({r[cols[c]]!r})")
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        _fail(path, f"line {i + 2}, column {wanted[j]}: {values[i, j]} (NaN or inf)")
    out = {c: values[:, j] for j, c in enumerate(wanted)}
    dt = np.diff(out["t"])
    if np.any(np.abs(dt - Ts) > TIME_RTOL * Ts + 1e-12):
        k = int(np.argmax(np.abs(dt - Ts)))
        _fail(path, f"time is not uniform at Ts={Ts}: step {dt[k]:.6g} s at line {k + 3}")
    return out


def load_experiment(directory) -> Experiment:
    """Read an experiment directory (``experiment.json`` and one CSV per trial)."""
    directory = Path(directory)
    path = directory / EXPERIMENT_FILE
    if not directory.is_dir():
        _fail(directory, "not a directory")
    meta = read_json(path)
    if not isinstance(meta, dict):
        _fail(path, "expected a JSON object with 'Ts' and 'trials'")
    if "Ts" not in meta:
        _fail(path, "missing 'Ts'")
    Ts = _number(path, "Ts", meta["Ts"])
    if Ts <= 0:
        _fail(path, f"Ts must be positive, got {Ts}")
    trials = meta.get("trials")
    if not isinstance(trials, dict) or not trials:
        _fail(path, "'trials' must be a non-empty object")
    out = {}
    for name, entry in trials.items():
        if not isinstance(entry, dict):
            _fail(path, f"trial {name}: expected an object")
        for key in ("file", "vehicle", "preview", "W_t", "W_v", "W_w"):
            if key not in entry:
                _fail(path, f"trial {name}: missing {key!r}")
        if not isinstance(entry["file"], str):
            _fail(path, f"trial {name}: 'file' must be a string")
        if not isinstance(entry["preview"], bool):
            _fail(path, f"trial {name}: 'preview' must be true or false")
        veh, veh_name = _vehicle(path, name, entry["vehicle"])
        amps = {k: _number(path, f"trial {name} {k}", entry[k], minimum=0)
                for k in ("W_t", "W_v", "W_w")}
        try:
            spec = TrialSpec(veh, **amps, preview=entry["preview"], vehicle_name=veh_name)
        except ValueError as e:
            _fail(path, f"trial {name}: {e}")
        csv_path = directory / entry["file"]
        s = _read_csv(csv_path, Ts)
        f_v_dot = s["f_v_dot"] if "f_v_dot" in s else np.asarray(central_difference(s["f_v"], Ts))
        out[name] = TrialData(spec, s["f_t"], s["f_v"], s["f_w"], f_v_dot, s.get("delta"))
    return Experiment(Ts, out)


def load_params(path) -> dict:
    """Read a parameter file: the eleven keys, each a number or an object keyed by
    vehicle name; every value is checked against its physical range."""
    table = read_json(path)
    if not isinstance(table, dict):
        _fail(path, "expected a JSON object of parameters")
    unknown = [k for k in table if k not in PARAM_NAMES]
    if unknown:
        _fail(path, f"unknown parameter(s) {', '.join(unknown)}")
    missing = [k for k in PARAM_NAMES if k not in table]
    if missing:
        _fail(path, f"missing parameter(s) {', '.join(missing)}")
    for name, value in table.items():
        if isinstance(value, dict) and not value:
            _fail(path, f"parameter {name}: empty per-vehicle object")
        items = value.items() if isinstance(value, dict) else [(None, value)]
        for vehicle, v in items:
            where = name if vehicle is None else f"{name} ({vehicle})"
            v = _number(path, f"parameter {where}", v)
            lo, hi = PHYSICAL_RANGE[name]
            if not lo <= v <= hi:
                _fail(path, f"parameter {where}={v:g} is outside its physical range [{lo:g}, {hi:g}]")
    return table


def check_params_cover(path, table: dict, vehicles) -> None:
    """Every vehicle of the experiment must have a value for every parameter."""
    for v in vehicles:
        try:
            params_for_vehicle(table, v)
        except ValueError as e:
            _fail(path, str(e))


# ---------------------------------------------------------------------------
# Writing.


def csv_text(columns: dict[str, np.ndarray]) -> str:
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], float) for n in names])
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.17g")
    return buf.getvalue()


def write_files(directory, files: dict[str, str]) -> None:
    """Write text files into ``directory`` (created if needed), each atomically."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _fail(directory, f"cannot create directory ({e.strerror})")
    staged = []
    try:
        for name, text in files.items():
            fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.", suffix=".tmp")
            with os.fdopen(fd, "w") as f:
                f.write(text)
            staged.append((tmp, directory / name))
        for tmp, final in staged:
            os.replace(tmp, final)
    except OSError as e:
        for tmp, _ in staged:
            Path(tmp).unlink(missing_ok=True)
        _fail(directory, f"cannot write ({e.strerror})")


def write_npz(path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays to the ``.npz`` file ``path`` atomically (its folder created)."""
    path, tmp = Path(path), None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        _fail(path, f"cannot write ({e.strerror})")


def experiment_files(experiment: Experiment) -> dict[str, str]:
    """The files of an experiment directory, as text."""
    meta = {"Ts": experiment.Ts, "trials": {}}
    files = {}
    for name, trial in experiment.trials.items():
        spec = trial.spec
        if spec.vehicle_name in VEHICLES and VEHICLES[spec.vehicle_name] == spec.vehicle:
            vehicle = spec.vehicle_name
        else:
            vehicle = {f: getattr(spec.vehicle, f) for f in VEHICLE_FIELDS}
            vehicle["name"] = spec.vehicle_name
        meta["trials"][name] = {"file": f"{name}.csv", "vehicle": vehicle,
                                "preview": spec.preview, "W_t": spec.W_t, "W_v": spec.W_v,
                                "W_w": spec.W_w}
        cols = {"t": experiment.time(name), "f_t": trial.f_t, "f_v": trial.f_v,
                "f_w": trial.f_w, "f_v_dot": trial.f_v_dot}
        if trial.delta is not None:
            cols["delta"] = trial.delta
        files[f"{name}.csv"] = csv_text(cols)
    files[EXPERIMENT_FILE] = json.dumps(meta, indent=2) + "\n"
    return files


def json_text(obj) -> str:
    return json.dumps(obj, indent=2) + "\n"

