"""Numba weakly compressible SPH fluid solver (DualSPHysics-style), 2-D and 3-D.

Public API: FLUID_SECTION (the [fluid] case schema), FluidSolver, FluidDivergence.
See docs/fluid.md.
"""
from .section import FLUID_SECTION, normalise
from .solver import FluidDivergence, FluidSolver

__all__ = ["FLUID_SECTION", "FluidSolver", "FluidDivergence", "normalise"]
