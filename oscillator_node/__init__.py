"""oscillator_node: the first mass of the partitioned two-mass oscillator (the coupling proof).

It plays the first participant's role, as the fluid does in FSI: it proposes each window,
reads the partner body's state, integrates its own mass and writes the coupling-spring force
on the partner. The partner is a structure node with the `mass` backend (or an FMU).
"""
