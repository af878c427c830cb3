"""Who writes what: the data contract of a run, from the case's `coupling.exchange`.

Each coupled body has two exchanges, as preCICE declares them: its loads (force, moment)
from one participant to another, and its state (position, orientation, velocity, angular
velocity) back. Multi-coupling here is a star: one participant, the hub (the fluid, the load
or the oscillator node), writes the loads of every body and proposes every window; each
other participant (a structure process) writes the state of the bodies it owns. A meadow is
one fluid and any number of structure processes, each owning some blades.

The default, when the case declares no exchange: every `structure` participant writes the
state of the bodies in its own `bodies` table, and the case's one other participant writes
their loads. `resolve_exchange` turns either form into the explicit list (every entry with
its bodies) that the broker validates, sends to every participant with its CONFIG, and
`Topology` reads.
"""
from __future__ import annotations

from dataclasses import dataclass

from .schema import CaseError, Table, optional, required

LOADS, STATE = "loads", "state"

EXCHANGE = Table({
    "data": required(str, "what flows: \"loads\" (force and moment per node, N and N m) or "
                     "\"state\" (position, orientation, velocity and angular velocity per "
                     "node)", choices=(LOADS, STATE)),
    "from": required(str, "the participant that writes it"),
    "to": required(str, "the participant that reads it"),
    "bodies": optional(list, [], "the bodies it concerns; empty: every body in the state "
                       "writer's `bodies` table", item=str),
})


@dataclass(frozen=True)
class Topology:
    """The star of a run: `hub` writes every body's loads and proposes the windows (None in a
    run without bodies); `owners[body]` writes that body's state."""

    participants: tuple[str, ...]
    hub: str | None
    owners: dict[str, str]

    @classmethod
    def from_exchange(cls, participants, exchange: list[dict],
                      origin: str = "coupling.exchange") -> "Topology":
        participants = tuple(participants)
        if not exchange:
            return cls(participants, None, {})
        loads, state = {}, {}
        for i, e in enumerate(exchange):
            where = f"{origin}[{i}]"
            for end in ("from", "to"):
                if e[end] not in participants:
                    raise CaseError(f"{where}.{end} = {e[end]!r} is not one of the "
                                    f"participants {list(participants)}")
            if e["from"] == e["to"]:
                raise CaseError(f"{where}: from and to are both {e['from']!r}")
            if not e["bodies"]:
                raise CaseError(f"{where}.bodies is empty")
            book = loads if e["data"] == LOADS else state
            for body in e["bodies"]:
                if body in book:
                    raise CaseError(f"{where}: the {e['data']} of body {body!r} are written "
                                    f"twice (also by {book[body][0]!r})")
                book[body] = (e["from"], e["to"])
        for body in sorted(set(loads) | set(state)):
            if body not in loads or body not in state:
                lacks = LOADS if body not in loads else STATE
                raise CaseError(f"{origin}: body {body!r} has no {lacks} exchange (each body "
                                f"needs both: loads one way, state the other)")
            if state[body] != loads[body][::-1]:
                raise CaseError(f"{origin}: body {body!r} takes its loads from "
                                f"{loads[body][0]!r} to {loads[body][1]!r} but its state from "
                                f"{state[body][0]!r} to {state[body][1]!r}; the state must go "
                                f"back the way the loads came")
        hubs = sorted({w for w, _ in loads.values()})
        if len(hubs) > 1:
            raise CaseError(f"{origin}: {' and '.join(map(repr, hubs))} both write loads; "
                            f"multi-coupling is a star here: one participant (the fluid) writes "
                            f"every body's loads and proposes the windows, the others write "
                            f"states")
        hub = hubs[0]
        owners = {b: w for b, (w, _) in state.items()}
        if hub in owners.values():
            raise CaseError(f"{origin}: {hub!r} writes loads and also the state of bodies "
                            f"{sorted(b for b, w in owners.items() if w == hub)}; the hub writes "
                            f"loads only")
        idle = [p for p in participants if p != hub and p not in owners.values()]
        if idle:
            raise CaseError(f"{origin}: participant(s) {idle} take part in no exchange")
        # bodies in participant order, each participant's in the order it declared them
        ordered = {b: owners[b] for p in participants for b in _in_order(exchange, p)
                   if owners.get(b) == p}
        return cls(participants, hub, ordered)

    @property
    def leaves(self) -> tuple[str, ...]:
        """The state writers, in the order of coupling.participants."""
        return tuple(p for p in self.participants if p in self.owners.values())

    def bodies_of(self, name: str) -> list[str]:
        """The bodies a participant couples: all of them for the hub, its own for a leaf."""
        if name == self.hub:
            return list(self.owners)
        return [b for b, w in self.owners.items() if w == name]

    def peers(self, name: str) -> tuple[str, ...]:
        """Whom `name` exchanges data with."""
        if self.hub is None:
            return ()
        return self.leaves if name == self.hub else (self.hub,) if name in self.leaves else ()

    def writes(self, name: str) -> str | None:
        """LOADS for the hub, STATE for a leaf, None for a participant alone."""
        return LOADS if name == self.hub else STATE if name in self.leaves else None


def _in_order(exchange: list[dict], participant: str) -> list[str]:
    return [b for e in exchange if e["data"] == STATE and e["from"] == participant
            for b in e["bodies"]]


def resolve_exchange(case: dict, origin: str) -> list[dict]:
    """The explicit exchange list of a validated case (module docstring); raises CaseError
    naming the key for a contract that does not hold together."""
    names = case["coupling"]["participants"]
    declared = case["coupling"]["exchange"]
    owned = {n: list((case[n].get("bodies") or {}).keys()) for n in names
             if case[n].get("node") == "structure"}
    if not declared:
        if not owned or not any(owned.values()):
            return []
        others = [n for n in names if n not in owned]
        if len(others) != 1:
            raise CaseError(f"{origin}: coupling.exchange is not given and cannot be implied: "
                            f"the structure participants {sorted(owned)} need exactly one other "
                            f"participant to write their loads, the case has {others}; declare "
                            f"[[coupling.exchange]] tables (data, from, to, bodies)")
        hub = others[0]
        exchange = []
        for n, bodies in owned.items():
            if bodies:
                exchange.append({"data": LOADS, "from": hub, "to": n, "bodies": bodies})
                exchange.append({"data": STATE, "from": n, "to": hub, "bodies": bodies})
    else:
        exchange = []
        for i, e in enumerate(declared):
            writer = e["to"] if e["data"] == LOADS else e["from"]
            bodies = list(e["bodies"])
            if not bodies:
                if writer not in owned:
                    raise CaseError(f"{origin}: coupling.exchange[{i}].bodies is empty and "
                                    f"{writer!r} is not a structure participant whose bodies "
                                    f"it could mean; name the bodies")
                bodies = owned[writer]
            exchange.append({**e, "bodies": bodies})
    Topology.from_exchange(names, exchange, f"{origin}: coupling.exchange")
    for n, bodies in owned.items():
        written = {b for e in exchange if e["data"] == STATE and e["from"] == n
                   for b in e["bodies"]}
        if set(bodies) != written:
            extra, missing = sorted(written - set(bodies)), sorted(set(bodies) - written)
            raise CaseError(f"{origin}: coupling.exchange: participant {n!r} has bodies "
                            f"{bodies} in its table but the exchange makes it write the state "
                            f"of {sorted(written)}" + (f" (not in its table: {extra})" if extra
                                                       else f" (left out: {missing})"))
    return exchange
