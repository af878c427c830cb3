"""The [fluid] section: validation errors name the key; validated sections are accepted again."""
import pytest

from protocol.schema import CaseError, validate
from fluid_node.sph import FLUID_SECTION, normalise

BASE = dict(dimensions=2, dp=0.05, boxes=[dict(min=[0, 0], max=[1, 1])],
            fills=[dict(min=[0, 0], max=[0.5, 0.5])])


def test_defaults_and_revalidation():
    s = normalise(BASE)
    assert s["gravity"] == [0.0, -9.81] and s["cfl"] == 0.2
    assert s["viscosity"]["model"] == "artificial"
    assert s["density_diffusion"]["model"] == "fourtakas"
    # the broker validates the case first; the node must accept that copy, and its own output
    assert normalise(validate(FLUID_SECTION, BASE, "fluid", "case.toml")) == s
    assert normalise(s) == s


@pytest.mark.parametrize("change,words", [
    ({"dimensions": 4}, "fluid.dimensions must be 2 or 3"),
    ({"cfl": -1.0}, "fluid.cfl must be positive"),
    ({"viscosity": {"model": "sph"}}, "fluid.viscosity.model must be one of"),
    ({"bogus": 1}, "unknown key 'fluid.bogus'"),
    ({"gravity": [0, 0, -9.81]}, "fluid.gravity must have 2 components"),
    ({"domain": {"periodic": ["y"]}}, "axis 'y' does not exist in 2-D"),
    ({"domain": {"periodic": ["x"]}}, "periodic needs domain.min and domain.max"),
    ({"fills": []}, "at least one fluid region"),
    ({"probes": {"p": {"kind": "elevation", "point": [0.1, 0.2]}}}, "probes.p.point must have 1"),
])
def test_errors_name_the_key(change, words):
    with pytest.raises(CaseError) as err:
        normalise({**BASE, **change}, "case.toml")
    assert words in str(err.value) and "case.toml" in str(err.value)


def test_solver_rejects_too_short_periodic_axis():
    from fluid_node.sph import FluidSolver
    sec = dict(dimensions=2, dp=0.01, h_swl=0.1, gravity=[0.0, 0.0],
               fills=[dict(min=[0, 0], max=[0.04, 0.2])],
               domain=dict(min=[0, 0], max=[0.04, 0.2], periodic=["x"]))
    with pytest.raises(CaseError) as err:
        FluidSolver(sec, "case.toml")
    assert "fluid.domain.periodic" in str(err.value) and "case.toml" in str(err.value)


def test_docs_examples_are_valid():
    """The TOML examples in docs/fluid.md validate, and the 2-D one builds the DualSPHysics
    particle count (21,001 with one wall layer there; 20,000 fluid here)."""
    import re
    import tomllib
    from pathlib import Path
    from fluid_node.sph import FluidSolver
    text = (Path(__file__).resolve().parents[2] / "docs" / "fluid.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert len(blocks) == 2
    for b in blocks:
        normalise(tomllib.loads(b)["fluid"], "docs/fluid.md")
    s = FluidSolver(tomllib.loads(blocks[0])["fluid"], "docs/fluid.md")
    assert s.particle_counts()["fluid"] == 20000
    assert s.probe_layout() == {"p_wall": (), "gauge": ()}
