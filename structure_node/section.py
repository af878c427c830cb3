"""The structure participant's case section: which backend, and its bodies.

    [structure]
    node = "structure"
    backend = "native"            # native | mass | fmu | python:package.module:Class
    gravity = [0, 0, -9.81]       # m/s^2, applied by the backend (self-weight)
    output_rate = 0               # Hz: rows written to results.h5 (0 = every window)
    [structure.bodies.<name>]     # keys defined by the backend

Kept free of heavy imports so the broker can validate a case quickly.
"""
from __future__ import annotations

from protocol.schema import (CaseError, Table, TableMap, non_negative, optional, required,
                             validate)

SECTION = Table({
    "node": required(str, "program of this participant", choices=("structure",)),
    "backend": optional(str, "native", "structural model: native (co-rotational beam), mass "
                        "(point mass on a spring), fmu, or python:package.module:Class (imported "
                        "from the working directory first, as python -m does; checked before "
                        "the run: imports, is a StructureBackend subclass with its methods)"),
    "fmu": optional(str, "", "path of the FMU, for backend = \"fmu\": a .fmu archive or a "
                    "source-FMU folder, relative to the working directory; checked before the "
                    "run (exists, is a zip or folder with a co-simulation modelDescription.xml "
                    "and binaries/ or sources/), built in the structure process"),
    "gravity": optional(list, [0.0, 0.0, -9.81], "gravity acceleration", unit="m/s^2",
                        item=float, length=3),
    "output_rate": optional(float, 0.0, "rate of the rows written to results.h5 under "
                            "bodies/<body>/: one row in each 1/output_rate of simulated time "
                            "(the first window ending at or after each multiple), plus the first "
                            "and last windows; 0 = every coupling window", unit="Hz",
                            check=non_negative, expect="0 (every window) or a positive rate"),
    "bodies": required(dict, "one table per body, keys defined by the backend"),
})


def validate_section(raw: dict, where: str, origin: str) -> dict:
    from .backends import backend_body_schema  # local: keeps the broker's import light

    section = validate(Table(dict(SECTION.fields, bodies=optional(dict, {}))), raw, where, origin)
    if "bodies" not in raw:
        raise CaseError(f"{origin}: missing table [{where}.bodies] (one table per body)")
    schema = backend_body_schema(section["backend"], f"{where}.backend", origin)
    if schema is not None:
        section["bodies"] = validate(TableMap(schema, min_items=1), raw["bodies"],
                                     f"{where}.bodies", origin)
    if section["backend"] == "fmu":
        checked = set()
        for body, table in section["bodies"].items():
            if not isinstance(table, dict):
                continue
            key = f"{where}.bodies.{body}.fmu" if table.get("fmu") else f"{where}.fmu"
            path = table.get("fmu") or section["fmu"]
            if not path:
                raise CaseError(f"{origin}: {where}.bodies.{body}: no FMU given: set {where}.fmu "
                                f"(one FMU for every body) or {where}.bodies.{body}.fmu")
            if path not in checked:
                check_fmu_path(path, key, origin)
                checked.add(path)
    return section


def check_fmu_path(path: str, key: str, origin: str) -> None:
    """What can be known of an FMU without building or loading it (milliseconds): the path
    exists, relative to the working directory as the structure process resolves it
    (structure_node/fmu/build.py: `Path(path).expanduser()` in the process's working
    directory, which `cosim run` gives its children), and it is an FMU: a zip archive or a
    folder holding a modelDescription.xml whose root is fmiModelDescription with a
    <CoSimulation> element, and a binaries/ or sources/ folder to load or build it from.
    Building a source FMU (CMake, seconds) and loading its binary are left to the run."""
    import os
    import xml.etree.ElementTree as ET
    import zipfile
    from pathlib import Path

    p = Path(path).expanduser()
    full = p if p.is_absolute() else Path(os.getcwd()) / p
    head = f"{origin}: {key} = {path!r}"
    where = "" if p.is_absolute() else f" (relative to the working directory {os.getcwd()})"
    want = "a .fmu archive or a source-FMU folder (modelDescription.xml and sources/)"
    if full.is_dir():
        names = {f"{c.name}/" if c.is_dir() else c.name for c in full.iterdir()}
        md = full / "modelDescription.xml"
        if not md.is_file():
            raise CaseError(f"{head}: the folder {full}{where} holds no modelDescription.xml; "
                            f"expected {want}")
        read = md.read_bytes
    elif full.is_file():
        if not zipfile.is_zipfile(full):
            raise CaseError(f"{head}: {full}{where} is not a zip archive, so not an FMU; "
                            f"expected {want}")
        try:
            with zipfile.ZipFile(full) as z:
                members = z.namelist()
                names = {m.split("/", 1)[0] + ("/" if "/" in m else "") for m in members}
                data = z.read("modelDescription.xml") if "modelDescription.xml" in members \
                    else None
        except (OSError, zipfile.BadZipFile) as e:
            raise CaseError(f"{head}: cannot read the archive {full} ({e})") from None
        if data is None:
            raise CaseError(f"{head}: the archive {full}{where} holds no modelDescription.xml "
                            f"at its top level, so it is not an FMU; expected {want}")
        read = lambda: data  # noqa: E731
    else:
        raise CaseError(f"{head}: {full}{where} does not exist; expected {want}")
    try:
        root = ET.fromstring(read())
    except (ET.ParseError, OSError) as e:
        raise CaseError(f"{head}: the modelDescription.xml of {full} is not readable XML "
                        f"({e})") from None
    if root.tag != "fmiModelDescription":
        raise CaseError(f"{head}: the modelDescription.xml of {full} is not an FMI model "
                        f"description (root element <{root.tag}>, expected "
                        f"<fmiModelDescription>)")
    if root.find("CoSimulation") is None:
        raise CaseError(f"{head}: {full} is not a co-simulation FMU (its modelDescription.xml "
                        f"has no <CoSimulation> element), which the fmu backend needs")
    if not ({"binaries/", "sources/"} & names):
        raise CaseError(f"{head}: {full} has neither binaries/ nor sources/, so there is "
                        f"nothing to load or build")
