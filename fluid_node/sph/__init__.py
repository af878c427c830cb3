"""Numba weakly compressible SPH fluid solver (DualSPHysics-style), 2-D and 3-D.

Public API: FLUID_SECTION (the [fluid] case schema), FluidSolver, FluidDivergence.
See docs/fluid.md.
"""
import os

import numba

# Numba's OpenMP layer cost ~8 ms per parallel region on this project's 2-core VMs, more than
# a whole 2-D step; the solver opens two regions per step, so prefer the workqueue layer
# unless the user chose one (NUMBA_THREADING_LAYER). Serial (1-thread) runs use no layer.
# workqueue must not be entered from two Python threads at once: drive one solver per thread.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

from .section import FLUID_SECTION, normalise
from .solver import FluidDivergence, FluidSolver

__all__ = ["FLUID_SECTION", "FluidSolver", "FluidDivergence", "normalise"]
