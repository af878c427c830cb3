"""The structure backend interface: what any structural model implements to be coupled.

A backend owns one or more bodies. The structure node drives it once per coupling window:

    backend = SomeBackend(bodies_section, gravity)   # validated case section
    backend.node_counts()          -> {body: n_nodes}
    backend.state()                -> {body: BodyState}     (the initial state before any advance)
    token = backend.save_state()   # before a window, when the coupling scheme asks for it
    backend.advance(t, dt, loads)  # loads: {body: NodalLoads}, held constant over [t, t+dt]
    backend.state()                -> {body: BodyState}     (at t + dt)
    backend.restore_state(token)   # when an implicit scheme repeats the window
    backend.finalize()

A backend may take as many internal substeps as it needs inside [t, t + dt]. It must raise
`BackendError` (naming the body, the time and the cause) rather than return non-finite state.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from protocol.data import BodyState, NodalLoads


class BackendError(RuntimeError):
    """A structural backend failed: bad parameters, no convergence, non-finite state."""


class StructureBackend(ABC):
    """Base class for structure backends (native beam, FMU, mass-spring, user classes)."""

    #: False for backends that cannot save and restore their state (implicit coupling is refused).
    can_checkpoint: bool = True

    @abstractmethod
    def node_counts(self) -> dict[str, int]:
        """Interface nodes per body."""

    @abstractmethod
    def state(self) -> dict[str, BodyState]:
        """Current nodal state of every body."""

    @abstractmethod
    def advance(self, t: float, dt: float, loads: dict[str, NodalLoads]) -> None:
        """Advance every body from t to t + dt under the given nodal loads."""

    def set_initial_loads(self, loads: dict[str, NodalLoads]) -> None:
        """Loads acting at the start time (sent by the first participant before the first
        window), so that a backend can start from consistent accelerations. Optional."""

    def save_state(self) -> Any:
        raise BackendError(f"{type(self).__name__} cannot save its state")

    def restore_state(self, token: Any) -> None:
        raise BackendError(f"{type(self).__name__} cannot restore its state")

    def finalize(self) -> None:
        """Release resources (files, FMU instances)."""
