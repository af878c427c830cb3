"""Backend registry: the case's `backend` string -> the class that models the bodies.

    native                        the co-rotational beam (structure_node.beam)
    mass                          a point mass on a spring (structure_node.mass)
    fmu                           FMI 2.0 co-simulation FMUs through FMPy (structure_node.fmu)
    python:package.module:Class   any user class implementing StructureBackend
"""
from __future__ import annotations

import contextlib
import importlib
import inspect
import os
import sys

from protocol.schema import CaseError, Table

from .backend import StructureBackend


def _import_user_module(module_name: str):
    """Import a user backend's module the way `python -m` would find it: from the current
    working directory first. The installed `cosim` script's sys.path starts with its own
    bin folder, not the working directory, so without this `cosim` found
    `examples.user_backend` only when started as `python -m broker.cli`. The directory stays
    on sys.path (the module may import its siblings later, as under `python -m`)."""
    cwd = os.getcwd()
    if not any(os.path.abspath(p or os.curdir) == cwd for p in sys.path):
        sys.path.insert(0, cwd)
    # what the module prints while importing goes to stderr: `cosim check` keeps stdout JSON
    with contextlib.redirect_stdout(sys.stderr):
        return importlib.import_module(module_name)


def _load_user_class(spec: str, where: str, origin: str):
    target = spec[len("python:"):]
    if target.count(":") != 1 or not all(target.split(":")):
        raise CaseError(f"{origin}: {where} = {spec!r}: expected python:package.module:Class")
    module_name, class_name = target.split(":")
    head = f"{origin}: {where} = {spec!r}"
    try:
        module = _import_user_module(module_name)
    except ImportError as e:
        raise CaseError(f"{head}: cannot import {module_name!r} ({e}; looked in the working "
                        f"directory {os.getcwd()} and sys.path)") from None
    except (Exception, SystemExit) as e:   # the module itself failed: one line, no traceback
        raise CaseError(f"{head}: importing {module_name!r} raised {_exception(e)}") from None
    try:
        cls = getattr(module, class_name)
    except AttributeError:
        raise CaseError(f"{head}: module {module_name!r} has no attribute {class_name!r}") \
            from None
    except (Exception, SystemExit) as e:   # a module __getattr__ that fails
        raise CaseError(f"{head}: looking up {class_name!r} in {module_name!r} raised "
                        f"{_exception(e)}") from None
    if not (isinstance(cls, type) and issubclass(cls, StructureBackend)):
        what = "a class" if isinstance(cls, type) else type(cls).__name__
        raise CaseError(f"{head}: {class_name!r} is not a StructureBackend subclass in "
                        f"{module_name!r} (it is {what}; derive it from "
                        f"structure_node.backend.StructureBackend)")
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise CaseError(f"{head}: {class_name!r} does not implement the StructureBackend "
                        f"method(s) {missing}")
    body = getattr(cls, "BODY", None)
    if body is not None and not isinstance(body, Table):
        raise CaseError(f"{head}: {class_name}.BODY must be a protocol.schema.Table (the schema "
                        f"of one body table) or absent, got {type(body).__name__}")
    try:
        inspect.signature(cls).bind({}, (0.0, 0.0, 0.0))
    except TypeError as e:
        raise CaseError(f"{head}: {class_name}(bodies, gravity) cannot be called as the "
                        f"structure node calls it ({e})") from None
    except ValueError:   # no signature to inspect (a C extension class): leave it to the run
        pass
    return cls


def _exception(e: BaseException) -> str:
    """'RuntimeError: boom', on one line."""
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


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
