"""Helpers for the FMU backend tests: the project's source FMUs, built once (cached under
$COSIM_FMU_CACHE or ~/.cache/cosim/fmu) before the tests that run them."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SPRING_MASS = ROOT / "fmus" / "spring_mass"
BEAM = ROOT / "fmus" / "beam"


@pytest.fixture(scope="session")
def spring_mass_fmu() -> Path:
    from structure_node.fmu import resolve
    resolve(SPRING_MASS)      # first use builds (about 2 s), later sessions reuse the cache
    return SPRING_MASS


@pytest.fixture(scope="session")
def beam_fmu() -> Path:
    from structure_node.fmu import resolve
    resolve(BEAM)
    return BEAM


def copy_source_fmu(src: Path, dest: Path) -> Path:
    """A private, editable copy of a source FMU (symlinked sources resolved)."""
    shutil.copytree(src, dest, symlinks=False)
    return dest
