"""Classes that import fine but are not backends the structure node can run."""
from protocol.data import BodyState
from structure_node.backend import StructureBackend


class NotABackend:                      # not a StructureBackend subclass
    def __init__(self, bodies, gravity):
        pass


class Half(StructureBackend):           # lacks advance() and state()
    def __init__(self, bodies, gravity):
        pass

    def node_counts(self):
        return {}


class OneArgument(StructureBackend):    # cannot be called as cls(bodies, gravity)
    def __init__(self, bodies):
        pass

    def node_counts(self):
        return {}

    def state(self) -> dict[str, BodyState]:
        return {}

    def advance(self, t, dt, loads):
        pass


class BadSchema(OneArgument):
    BODY = {"nodes": 3}                 # a dict, not a protocol.schema.Table

    def __init__(self, bodies, gravity):
        pass


not_a_class = 42


class WrongState(StructureBackend):     # says one node, gives three
    def __init__(self, bodies, gravity):
        self.names = list(bodies)

    def node_counts(self):
        return {b: 1 for b in self.names}

    def state(self) -> dict[str, BodyState]:
        import numpy as np
        return {b: BodyState.at_rest(np.zeros((3, 3))) for b in self.names}

    def advance(self, t, dt, loads):
        pass
