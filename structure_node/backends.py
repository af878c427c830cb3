"""Backend registry: the case's `backend` string -> the class that models the bodies.

    native                        the co-rotational beam (structure_node.beam)
    mass                          a point mass on a spring (structure_node.mass)
    fmu                           FMI 2.0 co-simulation FMUs through FMPy (structure_node.fmu)
    python:package.module:Class   any user class implementing StructureBackend
"""
from __future__ import annotations

import importlib

from protocol.schema import CaseError, Table

from .backend import StructureBackend


def _load_user_class(spec: str, where: str, origin: str):
    target = spec[len("python:"):]
    if target.count(":") != 1:
        raise CaseError(f"{origin}: {where} = {spec!r}: expected python:package.module:Class")
    module_name, class_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise CaseError(f"{origin}: {where} = {spec!r}: cannot import {module_name!r} ({e})") \
            from None
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, StructureBackend)):
        raise CaseError(f"{origin}: {where} = {spec!r}: {class_name!r} is not a StructureBackend "
                        f"subclass in {module_name!r}")
    return cls


def backend_class(backend: str, where: str = "structure.backend", origin: str = "case"):
    if backend == "mass":
        from .mass import MassSpringBackend
        return MassSpringBackend
    if backend == "native":
        try:
            from .beam import BeamBackend
        except ImportError:
            raise CaseError(f"{origin}: {where} = 'native': the beam backend is not available "
                            f"in this build") from None
        return BeamBackend
    if backend == "fmu":
        from .fmu import FMUBackend
        return FMUBackend
    if backend.startswith("python:"):
        return _load_user_class(backend, where, origin)
    raise CaseError(f"{origin}: {where} must be native, mass, fmu or python:package.module:Class,"
                    f" got {backend!r}")


def backend_body_schema(backend: str, where: str, origin: str) -> Table | None:
    """The per-body Table of a backend (None: the backend validates its bodies itself)."""
    cls = backend_class(backend, where, origin)
    if backend == "native":
        from .beam import BEAM_BODY
        return BEAM_BODY
    return getattr(cls, "BODY", None)
