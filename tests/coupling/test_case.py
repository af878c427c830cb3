"""Case files: every defect is an error naming the file and the key."""
from __future__ import annotations

import pytest

from broker.case import apply_overrides, load_case, parse_override
from protocol.schema import CaseError

from .conftest import OSCILLATOR, cosim


def write(tmp_path, text):
    p = tmp_path / "case.toml"
    p.write_text(text)
    return p


BASE = OSCILLATOR.read_text()


def test_the_shipped_case_is_valid():
    case = load_case(OSCILLATOR)
    assert case["coupling"]["participants"] == ["mass1", "mass2"]
    assert case["mass2"]["bodies"]["mass2"]["substeps"] == 1   # default filled in


@pytest.mark.parametrize("edit, words", [
    (("[run]", "[run]\nbogus = 1"), "unknown key 'run.bogus'"),
    (("end_time = 1.0", "end_time = \"long\""), "run.end_time must be a number"),
    (("end_time = 1.0", "end_time = -1.0"), "run.end_time must be positive"),
    (("scheme = \"serial-implicit\"", "scheme = \"magic\""), "coupling.scheme must be one of"),
    (("mass = 1.0\nstiffness = 39", "stiffness = 39"), "missing required key 'mass1.mass'"),
    (("[mass2.bodies.mass2]\nmass = 1.0", "[mass2.bodies.mass2]\nmass = 0.0"),
     "mass2.bodies.mass2.mass must be positive"),
    (("backend = \"mass\"", "backend = \"nonsense\""), "mass2.backend must be"),
    (("node = \"oscillator\"", "node = \"weather\""), "mass1.node must be one of"),
    (("participants = [\"mass1\", \"mass2\"]", "participants = []"),
     "coupling.participants must be a list of at least 1 name"),
    (("participants = [\"mass1\", \"mass2\"]", "participants = [\"mass1\"]"),
     "unknown key 'mass2'"),
])
def test_defects_name_the_file_and_key(tmp_path, edit, words):
    old, new = edit
    assert old in BASE
    path = write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(CaseError) as err:
        load_case(path)
    assert words in str(err.value)
    assert str(path) in str(err.value)


def test_unknown_top_level_table(tmp_path):
    with pytest.raises(CaseError, match="unknown key 'extra'"):
        load_case(write(tmp_path, BASE + "\n[extra]\na = 1\n"))


def test_parallel_explicit_needs_a_fixed_window():
    with pytest.raises(CaseError, match="coupling.window must be positive"):
        load_case(OSCILLATOR, ["coupling.scheme=parallel-explicit"])


def test_overrides_are_typed_and_bare_strings_allowed():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a.b=[1.0, 2.0]") == (["a", "b"], [1.0, 2.0])
    assert parse_override("structure.backend=fmu") == (["structure", "backend"], "fmu")
    case = apply_overrides({"run": {"end_time": 1.0}}, ["run.end_time=2.5"])
    assert case["run"]["end_time"] == 2.5
    with pytest.raises(CaseError, match="expected KEY=VALUE"):
        parse_override("novalue")


def test_cli_reports_a_bad_case_in_one_line_without_traceback(tmp_path):
    path = write(tmp_path, BASE.replace("end_time = 1.0", "end_time = \"x\""))
    proc = cosim("run", path, "--out", tmp_path / "out")
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "run.end_time must be a number" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()   # nothing started, nothing half-written


def test_cli_rejects_bad_arguments_in_one_line():
    proc = cosim("run")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    proc = cosim("run", OSCILLATOR, "--set", "oops")
    assert proc.returncode == 2 and "expected KEY=VALUE" in proc.stderr
    proc = cosim("run", "missing.toml")
    assert proc.returncode == 2 and "not found" in proc.stderr
