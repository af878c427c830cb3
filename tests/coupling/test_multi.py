"""Many participants: one hub and several structure processes (protocol.topology).

The star of three masses (cases/oscillator_star.toml) has an exact discrete answer: at
convergence, serial-implicit coupling is the monolithic trapezoidal solution of the
three-mass system, whichever process owns which partner. Real processes over Zenoh
loopback, through `cosim run`.
"""
from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from broker.case import validate_case
from protocol.schema import CaseError

from .conftest import ROOT, cosim, monolithic_masses
from .test_faults import _children

STAR = ROOT / "cases" / "oscillator_star.toml"
K = 4 * np.pi ** 2
K12 = 16 * np.pi ** 2
K3 = 16 * np.pi ** 2


def star_raw() -> dict:
    with open(STAR, "rb") as f:
        return tomllib.load(f)


def one_structure_raw() -> dict:
    """The same three masses with both partners in one structure process."""
    raw = star_raw()
    raw["coupling"]["participants"] = ["mass1", "both"]
    del raw["coupling"]["exchange"]       # the implied contract
    raw["both"] = {"node": "structure", "backend": "mass", "gravity": [0.0, 0.0, 0.0],
                   "bodies": {"m2": raw["left"]["bodies"]["m2"],
                              "m3": raw["right"]["bodies"]["m3"]}}
    del raw["left"], raw["right"]
    return raw


def write_toml(raw: dict, path: Path) -> Path:
    def value(v):
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = []

    def table(name, t):
        plain = {k: v for k, v in t.items() if not isinstance(v, dict)
                 and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        lines.append(f"[{name}]")
        lines.extend(f"{k} = {value(v)}" for k, v in plain.items())
        for k, v in t.items():
            if isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    lines.append(f"[[{name}.{k}]]")
                    lines.extend(f"{a} = {value(b)}" for a, b in item.items())
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{name}.{k}", v)

    for name, t in raw.items():
        table(name, t)
    path.write_text("\n".join(lines) + "\n")
    return path


def run(case: Path, out: Path, *sets: str) -> dict:
    args = ["run", case, "--out", out]
    for s in sets:
        args += ["--set", s]
    proc = cosim(*args)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    with h5py.File(out / "results.h5", "r") as f:
        return {"u1": f["participants/mass1/displacement"][:],
                "u2": f["bodies/m2/node_position"][:, 0, 0],
                "u3": f["bodies/m3/node_position"][:, 0, 0],
                "v2": f["bodies/m2/node_velocity"][:, 0, 0],
                "dt": f["coupling/mass1/dt"][:],
                "iterations": f["coupling/mass1/iterations"][:],
                "groups": sorted(f["coupling"].keys()),
                "leaf_iterations": {n: f[f"coupling/{n}/iterations"][:]
                                    for n in f["coupling"].keys() if n != "mass1"}}


def monolithic_star(dts, u0=1.0):
    """The three masses in one piece, trapezoidal rule (unit masses)."""
    Kmat = np.array([[K + 2 * K12, -K12, -K12], [-K12, K + K12, 0.0], [-K12, 0.0, K3 + K12]])
    return monolithic_masses(dts, Kmat, [u0, 0.0, 0.0])


def test_a_star_of_three_processes_reaches_the_monolithic_solution(tmp_path):
    r = run(STAR, tmp_path / "star")
    assert r["groups"] == ["left", "mass1", "right"]
    ref = monolithic_star(r["dt"])
    got = np.column_stack([r["u1"], r["u2"], r["u3"]])
    rel = np.abs(got - ref).max() / np.abs(ref).max()
    print(f"star: relative deviation {rel:.2e}, iterations mean {r['iterations'].mean():.2f} "
          f"max {r['iterations'].max()}")
    # The fixed point of the joint iteration is the monolithic trapezoidal step; the case's
    # 1e-12 tolerance leaves far less than 1e-8 (the two-mass test's bound).
    assert rel < 1e-8
    assert len(r["dt"]) == 100
    # one verdict for all: every process repeated each window as often as the hub
    for name, its in r["leaf_iterations"].items():
        assert np.array_equal(its, r["iterations"]), name
    assert r["iterations"].max() > 1


@pytest.mark.parametrize("scheme", ["serial-explicit", "serial-implicit",
                                    pytest.param("parallel-explicit", marks=pytest.mark.slow)])
def test_which_process_owns_a_body_does_not_change_the_answer(tmp_path, scheme):
    # Two structure processes, or one holding both bodies: the same arithmetic on the same
    # data in the same order (the joint state vector is ordered by body either way), so
    # the results agree to the last bit.
    sets = [f"coupling.scheme={scheme}"]
    if scheme == "parallel-explicit":
        sets.append("coupling.window=0.01")
    three = run(STAR, tmp_path / "three", *sets)
    two = run(write_toml(one_structure_raw(), tmp_path / "two.toml"), tmp_path / "two", *sets)
    assert two["groups"] == ["both", "mass1"]
    for key in ("u1", "u2", "u3", "v2", "iterations"):
        assert np.array_equal(three[key], two[key]), key
    # and the scheme did something: the partners move
    assert np.abs(three["u3"]).max() > 0.1


@pytest.mark.slow
def test_one_structure_process_killed_stops_everything_with_its_name(tmp_path):
    out = tmp_path / "run"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "broker.cli", "run", str(STAR), "--out", str(out),
         "--set", "run.end_time=10000", "--set", "coupling.scheme=serial-explicit",
         "--set", "output.flush_interval=0.1"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert launcher.poll() is None, launcher.communicate()
            assert time.monotonic() < deadline, "the run did not get going"
            try:
                with h5py.File(out / "results.h5", "r", swmr=True) as h:
                    if h["coupling/mass1/window"].shape[0] > 50:
                        break
            except (OSError, KeyError):
                pass
            time.sleep(0.2)
        kids = _children(launcher.pid)
        victim = [pid for pid, cmd in kids.items() if "--name right " in cmd]
        assert len(victim) == 1, kids
        os.kill(victim[0], signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 1
    last = stderr.strip().splitlines()[-1]
    assert "'right'" in last and "killed by signal 9 (SIGKILL)" in last, last
    with h5py.File(out / "results.h5", "r") as f:
        w = f["coupling/left/window"][:]
        assert w.size > 50 and np.array_equal(w, np.arange(w.size))


def _check(raw: dict) -> dict:
    return validate_case(raw, "star.toml")


def test_the_implied_contract_is_the_declared_one():
    declared = _check(star_raw())["coupling"]["exchange"]
    raw = star_raw()
    del raw["coupling"]["exchange"]
    assert _check(raw)["coupling"]["exchange"] == declared


@pytest.mark.parametrize("edit, words", [
    (lambda r: r["coupling"]["exchange"].pop(), "body 'm3' has no state exchange"),
    (lambda r: r["coupling"]["exchange"][3].update({"to": "left"}),
     "the state must go back the way the loads came"),
    (lambda r: (r["coupling"]["exchange"][2].update({"from": "left"}),
                r["coupling"]["exchange"][3].update({"to": "left"})),
     "multi-coupling is a star here"),
    (lambda r: r["coupling"]["exchange"][0].update({"from": "nobody"}),
     "coupling.exchange[0].from = 'nobody' is not one of the participants"),
    (lambda r: r["coupling"]["exchange"][1].update({"bodies": ["m2", "m3"]}),
     "the state of body 'm3' are written twice"),
    (lambda r: r["coupling"]["exchange"][0].update({"data": "forces"}),
     "coupling.exchange[0].data must be one of 'loads', 'state'"),
    (lambda r: (r["coupling"]["exchange"][0]["bodies"].append("m9"),
                r["coupling"]["exchange"][1]["bodies"].append("m9")),
     "participant 'left' has bodies ['m2'] in its table but the exchange makes it write"),
    (lambda r: (r["coupling"].pop("exchange"), r["coupling"]["participants"].append("mass4"),
                r.update({"mass4": copy.deepcopy(r["mass1"])})),
     "cannot be implied"),
    (lambda r: r["coupling"].update({"participants": ["mass1", "left", "left"]}),
     "names 'left' twice"),
])
def test_a_contract_that_does_not_hold_together_is_refused_naming_it(edit, words):
    raw = star_raw()
    edit(raw)
    with pytest.raises(CaseError) as e:
        _check(raw)
    assert words in str(e.value), str(e.value)


def test_the_star_as_the_participants_read_it():
    from protocol.topology import LOADS, STATE, Topology
    case = _check(star_raw())
    topo = Topology.from_exchange(case["coupling"]["participants"], case["coupling"]["exchange"])
    assert topo.hub == "mass1" and topo.leaves == ("left", "right")
    assert topo.bodies_of("mass1") == ["m2", "m3"]
    assert topo.bodies_of("left") == ["m2"] and topo.bodies_of("right") == ["m3"]
    assert topo.peers("mass1") == ("left", "right") and topo.peers("right") == ("mass1",)
    assert topo.writes("mass1") == LOADS and topo.writes("left") == STATE
    alone = Topology.from_exchange(["fluid"], [])
    assert alone.hub is None and alone.peers("fluid") == () and alone.writes("fluid") is None


def test_the_meadow_case_is_what_its_benchmark_writes():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_meadow
    assert (ROOT / "cases" / "meadow_2d_morison.toml").read_text() == bench_meadow.case_text()
    case = validate_case(tomllib.loads(bench_meadow.case_text()), "meadow")
    from protocol.topology import Topology
    topo = Topology.from_exchange(case["coupling"]["participants"], case["coupling"]["exchange"])
    assert topo.hub == "fluid" and topo.leaves == ("front", "middle", "back")
    assert [len(topo.bodies_of(p)) for p in topo.leaves] == [13, 14, 14]
    assert len(case["fluid"]["bodies"]) == 41
    rigid = validate_case(tomllib.loads(bench_meadow.case_text("rigid")), "rigid")
    assert rigid["back"]["bodies"]["blade40"]["youngs_modulus"] == pytest.approx(0.93e12)
    empty = validate_case(tomllib.loads(bench_meadow.case_text("empty")), "empty")
    assert empty["coupling"]["participants"] == ["fluid"] and not empty["fluid"]["bodies"]


@pytest.mark.slow
def test_the_meadow_runs_over_four_processes(tmp_path):
    r = cosim("run", ROOT / "cases" / "meadow_2d_morison.toml", "--out", tmp_path / "run",
              "--set", "run.end_time=0.02")
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "run" / "results.h5", "r") as f:
        assert sorted(f["coupling"].keys()) == ["back", "fluid", "front", "middle"]
        assert f["coupling/fluid/window"].shape[0] == 10          # 0.02 s / 0.002 s
        for name in ("blade00", "blade20", "blade40"):
            assert np.isfinite(f[f"bodies/{name}/tip_position"][:]).all()
            assert f[f"fluid/bodies/{name}/force"].shape[0] > 0


def test_a_wrong_initial_state_is_refused_before_the_run_starts(tmp_path):
    # Participant.initialize checks the initial data before it declares the interface, so
    # the broker never says START and no window is recorded.
    from .conftest import OSCILLATOR
    r = cosim("run", OSCILLATOR, "--out", tmp_path / "run", "--set",
              "mass2.backend=python:tests.coupling.bad_backends.shapes:WrongState")
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert "position of body 'mass2' has shape (3, 3), expected (1, 3)" in last, last
    assert "Traceback" not in r.stderr
    with h5py.File(tmp_path / "run" / "results.h5", "r") as f:
        path = "coupling/mass1/window"
        assert (f[path].shape[0] if path in f else 0) == 0
