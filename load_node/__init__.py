"""load_node: a first participant that applies a prescribed load history to one body.

It stands where the fluid would, so a structure backend can be driven through the real
coupling (processes, Zenoh, the broker) with loads known in advance: a force and moment on
one node, ramped linearly from zero over `ramp_time`, then held. Used by the
structure-only cases (cases/cantilever_elastica.toml) and the backend tests.
"""
