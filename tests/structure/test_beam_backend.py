"""BeamBackend as a structure backend: case validation, interface shapes, checkpoints,
many independent bodies."""
from __future__ import annotations

import numpy as np
import pytest

from protocol.data import NodalLoads
from protocol.schema import CaseError, describe
from structure_node.backend import BackendError, StructureBackend
from structure_node.beam import BEAM_BODY, BeamBackend, beam_body

from .beams import STRIP, backend, tip, tip_loads


def make(**overrides):
    table = dict(STRIP)
    table.update(overrides)
    return table


@pytest.mark.parametrize("overrides, key", [
    (dict(youngs_modulus=0.0), "youngs_modulus"),
    (dict(youngs_modulus=-2e11), "youngs_modulus"),
    (dict(density=0.0), "density"),
    (dict(length=0.0), "length"),
    (dict(elements=0), "elements"),
    (dict(length=1e-300, elements=1000), "elements"),       # zero-length elements
    (dict(width=0.0), "width"),
    (dict(thickness=-1e-3), "thickness"),
    (dict(section="circular"), "diameter"),                 # circular without a diameter
    (dict(diameter=0.01), "diameter"),                      # diameter on a rectangle
    (dict(section="hexagonal"), "section"),
    (dict(poisson_ratio=0.7), "poisson_ratio"),
    (dict(damping_ratio=1.5), "damping_ratio"),
    (dict(damping_ratio=-0.1), "damping_ratio"),
    (dict(damping_ratio=0.02, rayleigh_beta=1e-3), "damping_ratio"),
    (dict(rayleigh_alpha=-1.0), "rayleigh_alpha"),
    (dict(damping_frequency=3.0), "damping_frequency"),
    (dict(rho_inf=1.2), "rho_inf"),
    (dict(integrator="hht", rho_inf=0.3), "rho_inf"),
    (dict(integrator="newmark", newmark_beta=0.1), "newmark_beta"),
    (dict(direction=[0.0, 0.0, 0.0]), "direction"),
    (dict(direction=[1.0, 0.0]), "direction"),
    (dict(width_axis=[2.0, 0.0, 0.0]), "width_axis"),       # parallel to the axis
    (dict(support="glued"), "support"),
    (dict(clamped_nodes=[11]), "clamped_nodes"),
    (dict(substeps=0), "substeps"),
    (dict(newton_tolerance=0.0), "newton_tolerance"),
    (dict(newton_max_iterations=0), "newton_max_iterations"),
    (dict(mass="heavy"), "mass"),
    (dict(stiffness=3.0), "stiffness"),                     # unknown key
])
def test_invalid_parameters_name_the_key(overrides, key):
    with pytest.raises(CaseError, match=key):
        BeamBackend({"blade": make(**{"elements": 10, **overrides})}, (0.0, 0.0, 0.0))


def test_missing_required_key():
    table = make()
    del table["youngs_modulus"]
    with pytest.raises(CaseError, match="youngs_modulus"):
        BeamBackend({"blade": table})


def test_error_names_the_case_location():
    with pytest.raises(CaseError, match=r"case.toml: structure\.bodies\.blade\.density"):
        BeamBackend({"blade": make(density=-1.0)}, where="structure.bodies",
                    origin="case.toml")


def test_validated_table_validates_again_unchanged():
    from protocol.schema import validate
    once = validate(BEAM_BODY, make(), "bodies.b", "x")
    assert validate(BEAM_BODY, once, "bodies.b", "x") == once
    assert any(line.startswith("youngs_modulus: a number [Pa]") for line in describe(BEAM_BODY))


def test_derived_section_properties():
    body = beam_body("b", make(width=0.02, thickness=0.001, poisson_ratio=0.25))
    assert body.area == pytest.approx(2e-5)
    assert body.inertia_width == pytest.approx(0.02 * 1e-9 / 12)
    assert body.inertia_thickness == pytest.approx(1e-3 * 0.02 ** 3 / 12)
    assert body.shear_modulus == pytest.approx(2e11 / 2.5)
    # thin strip: J -> b t^3 / 3 (1 - 0.63 t / b)
    assert body.torsion_constant == pytest.approx(0.02 * 1e-9 / 3 * (1 - 0.63 * 0.05), rel=1e-3)
    assert np.allclose(body.frame, np.eye(3))  # axis x, width y, thickness z
    circ = beam_body("c", make(section="circular", width=0.0, thickness=0.0, diameter=0.01,
                               shear_modulus=8e10))
    assert circ.torsion_constant == pytest.approx(np.pi * 1e-8 / 32)
    assert circ.shear_modulus == 8e10
    # damping_ratio at the first bending frequency -> stiffness-proportional beta = 2 zeta / w1
    d = beam_body("d", make(damping_ratio=0.01))
    assert d.rayleigh_beta == pytest.approx(0.02 / d.first_bending_frequency())


def test_interface_shapes_and_initial_state():
    be = BeamBackend({"a": make(elements=4, base=[1.0, 2.0, 3.0]), "b": make(elements=7)})
    assert isinstance(be, StructureBackend) and be.can_checkpoint
    assert be.node_counts() == {"a": 5, "b": 8}
    st = be.state()["a"]
    assert st.position.shape == (5, 3) and st.orientation.shape == (5, 4)
    assert st.velocity.shape == (5, 3) and st.angular_velocity.shape == (5, 3)
    assert np.allclose(st.position[:, 0], 1.0 + np.linspace(0, 1, 5))
    assert np.allclose(st.orientation, [1.0, 0.0, 0.0, 0.0])


def test_loads_are_checked():
    be = backend(elements=4)
    with pytest.raises(BackendError, match="unknown beam body 'nope'"):
        be.advance(0.0, 1e-3, {"nope": NodalLoads.zeros(5)})
    with pytest.raises(BackendError, match=r"\[5, 3\]"):
        be.advance(0.0, 1e-3, {"beam": NodalLoads.zeros(4)})


def test_substeps_from_max_substep():
    be = backend(elements=4, substeps=2, max_substep=1e-4)
    assert be.substeps(1e-3)[0] == 10
    assert be.substeps(1e-4)[0] == 2
    be.advance(0.0, 1e-3, {})
    assert be.stats[0, 7] == 10


def test_save_restore_round_trip_is_bit_identical():
    be = backend(gravity=(0.0, 0.0, -9.81), elements=10)
    loads = tip_loads(be, force=(0.0, 0.3, 1.0), moment=(0.01, 0.0, 0.0))
    for k in range(3):
        be.advance(k * 1e-3, 1e-3, loads)
    token = be.save_state()
    before = be.state()["beam"]
    be.advance(3e-3, 1e-3, loads)
    first = be.state()["beam"]
    be.restore_state(token)
    restored = be.state()["beam"]
    for f in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(getattr(restored, f), getattr(before, f))
    # repeating the window (what an implicit coupling does) gives the identical answer
    be.advance(3e-3, 1e-3, loads)
    again = be.state()["beam"]
    for f in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(getattr(again, f), getattr(first, f))


def test_token_is_a_copy():
    be = backend(elements=4)
    token = be.save_state()
    be.advance(0.0, 1e-2, tip_loads(be, force=(0.0, 0.0, 1.0)))
    assert not np.array_equal(token[0], be._state)


def test_many_bodies_are_independent():
    """Three different bodies in one backend give bit-identical states to each one alone."""
    tables = {"a": make(elements=5), "b": make(elements=8, youngs_modulus=1e9, rho_inf=0.6),
              "c": make(elements=3, section="circular", width=0.0, thickness=0.0,
                        diameter=0.01, mass="lumped", direction=[0.0, 1.0, 1.0])}
    g = (0.0, 0.0, -9.81)
    together = BeamBackend(tables, g)

    def loads_for(be, name):
        n = be.node_counts()[name]
        f = np.zeros((n, 3))
        f[-1] = (0.1, 0.2, 0.3)
        return NodalLoads(f, np.zeros((n, 3)))

    for k in range(5):
        together.advance(k * 1e-3, 1e-3, {n: loads_for(together, n) for n in tables})
    for name, table in tables.items():
        alone = BeamBackend({name: table}, g)
        for k in range(5):
            alone.advance(k * 1e-3, 1e-3, {name: loads_for(alone, name)})
        a, b = alone.state()[name], together.state()[name]
        assert np.array_equal(a.position, b.position)
        assert np.array_equal(a.angular_velocity, b.angular_velocity)


def test_extra_supports():
    """Propped cantilever (clamped at node 0, pinned_nodes = [last]) and clamped-clamped beam
    under a uniform load: mid-span deflections q L^4 / (192 EI) and q L^4 / (384 EI) (linear
    regime, 10 elements: exact nodal values up to the O(alpha^2) nonlinearity, so 1e-3 is
    generous). A pin is a spherical joint: translations fixed, rotations free."""
    from .beams import strip_ei
    ei = strip_ei()
    q = 1e-4 * ei
    propped = backend(elements=10, pinned_nodes=[10])
    propped.solve_static(line_loads={"beam": (0.0, 0.0, q)}, load_steps=1)
    assert propped.state()["beam"].position[5][2] == pytest.approx(q / (192 * ei), rel=1e-3)
    clamped = backend(elements=10, clamped_nodes=[10])
    clamped.solve_static(line_loads={"beam": (0.0, 0.0, q)}, load_steps=1)
    assert clamped.state()["beam"].position[5][2] == pytest.approx(q / (384 * ei), rel=1e-3)


def test_pinned_base_swings_as_a_pendulum():
    """Pinned at node 0 only, a very stiff horizontal beam (E = 2e13, first elastic period
    0.03 s) released under gravity swings like a rigid rod: after 0.1 s its chord has turned
    (1/2) (3 g / 2 L) t^2 (measured within 0.4 %; the cos(theta) drop of the gravity
    moment at theta = 0.07 is 0.3 % and the elastic ringing a little more: 2 %)."""
    be = backend(gravity=(0.0, 0.0, -9.81), elements=10, support="pinned",
                 youngs_modulus=2e13)
    for k in range(100):
        be.advance(k * 1e-3, 1e-3, {})
    x, _, z = be.state()["beam"].position[-1]
    assert np.arctan2(-z, x) == pytest.approx(0.5 * 1.5 * 9.81 * 0.1 ** 2, rel=2e-2)


def test_set_state_resets_accelerations_and_respects_supports():
    be = backend(elements=4)
    v = np.ones((5, 3))
    be.set_state("beam", velocity=v)
    st = be.state()["beam"]
    assert np.all(st.velocity[0] == 0.0) and np.all(st.velocity[1:] == 1.0)
    be.advance(0.0, 1e-4, {})
    assert np.all(np.isfinite(be.state()["beam"].position))


def test_initial_loads_set_the_initial_accelerations():
    """set_initial_loads solves the start accelerations under the given loads: with the same
    loads as the first window the run is bit-identical to letting advance do it; with
    different initial loads it differs."""
    def first_window(initial):
        be = backend(gravity=(0.0, 0.0, -9.81), elements=6)
        loads = tip_loads(be, force=(0.0, 0.0, 2.0))
        if initial is not None:
            be.set_initial_loads(tip_loads(be, force=initial))
        be.advance(0.0, 1e-3, loads)
        return be.state()["beam"].position
    plain = first_window(None)
    assert np.array_equal(first_window((0.0, 0.0, 2.0)), plain)
    assert not np.array_equal(first_window((0.0, 0.0, 0.0)), plain)
