"""Native structural backend: co-rotational 3-D Euler-Bernoulli beams (blades), implicit
generalized-alpha time integration, static solver. See docs/beam.md.

Public API: `BEAM_BODY` (case table of one body), `BeamBackend(bodies, gravity)`,
`beam_body` (validate one table and derive its parameters), `BeamBody`.
"""
from .parameters import BEAM_BODY, BeamBody, beam_body
from .backend import BeamBackend

__all__ = ["BEAM_BODY", "BeamBackend", "BeamBody", "beam_body"]
