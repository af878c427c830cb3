"""Case files: loading, --set overrides and validation of the whole case.

A case is a TOML file with four fixed tables ([run], [coupling], [network], [output]) and one
table per participant named in coupling.participants. Each participant table has a `node`
key naming its program (fluid, structure, oscillator); that program's public
`validate_section` checks the rest, so the broker can reject a bad case before any process
starts while each node stays the owner of its own keys.
"""
from __future__ import annotations

import copy
import importlib
import tomllib
from pathlib import Path

from protocol.session import is_endpoint
from protocol.schema import CaseError, Table, non_negative, optional, positive, required, \
    validate

# node kind -> module exposing validate_section(raw, where, origin) and main(argv)
NODE_MODULES = {
    "fluid": "fluid_node.section",
    "structure": "structure_node.section",
    "oscillator": "oscillator_node.section",
    "load": "load_node.section",
}

SCHEMES = ("serial-explicit", "parallel-explicit", "serial-implicit")

RUN = Table({
    "name": optional(str, "", "label stored in the results (default: the case file's stem)"),
    "end_time": required(float, "simulated time to reach", unit="s", check=positive,
                         expect="positive"),
    "join_timeout": optional(float, 60.0, "how long the broker waits for every participant",
                             unit="s", check=positive, expect="positive"),
})

COUPLING = Table({
    "participants": required(list, "the participants: the first proposes windows, writes "
                             "loads and reads states (the fluid); the second reads loads and "
                             "writes states (the structure). One alone runs uncoupled (a "
                             "scene without bodies)", item=str,
                             check=lambda xs: len(xs) in (1, 2), expect="a list of 1 or 2 names"),
    "scheme": optional(str, "serial-explicit", "coupling scheme", choices=SCHEMES),
    "window": optional(float, 0.0, "fixed window size; 0 lets the first participant propose "
                       "each window (serial schemes only)", unit="s", check=non_negative,
                       expect="zero or positive"),
    "acceleration": optional(str, "iqn-ils", "implicit scheme: fixed-point acceleration",
                             choices=("constant", "aitken", "iqn-ils")),
    "relaxation": optional(float, 0.5, "constant relaxation, and the first iteration of "
                           "Aitken and IQN-ILS", check=lambda x: 0 < x <= 1, expect="in (0, 1]"),
    "max_iterations": optional(int, 50, "implicit scheme: iterations per window",
                               check=positive, expect="positive"),
    "on_max_iterations": optional(str, "stop", "what to do when a window does not converge "
                                  "within max_iterations", choices=("stop", "warn")),
    "relative_tolerance": optional(float, 1e-8, "implicit scheme: |H(x) - x| <= rel |H(x)| + "
                                   "abs for each state field", check=positive,
                                   expect="positive"),
    "absolute_tolerance": optional(float, 1e-14, "implicit scheme: absolute part of the "
                                   "convergence measure", check=non_negative,
                                   expect="zero or positive"),
    "iqn_reuse_windows": optional(int, 0, "IQN-ILS: earlier windows whose columns are reused",
                                  check=non_negative, expect="zero or positive"),
    "stall_timeout": optional(float, 0.0, "watchdog: a participant (or the broker) that "
                              "completes no window for this long stops the run, naming it and "
                              "its window; 0 chooses it from the run's own window times "
                              "(120 s until the first window is done, then the larger of 30 s "
                              "and 20 x the slowest window so far)", unit="s",
                              check=non_negative, expect="zero or positive"),
})

NETWORK = Table({
    "router": optional(str, "", "endpoint of an external Zenoh router (tcp/HOST:PORT); empty: "
                       "the broker embeds one", check=lambda e: e == "" or is_endpoint(e),
                       expect="empty or an endpoint like tcp/HOST:PORT"),
    "port": optional(int, 0, "port of the embedded router on loopback; 0 picks a free one",
                     check=lambda p: 0 <= p <= 65535, expect="a port number 0-65535"),
    "listen": optional(str, "tcp/127.0.0.1:0", "where each participant accepts direct peer "
                       "links (its data plane)", check=is_endpoint,
                       expect="an endpoint like tcp/HOST:PORT"),
})

OUTPUT = Table({
    "flush_interval": optional(float, 0.5, "seconds between HDF5 flushes (a killed broker "
                               "loses at most this much); 0 flushes after every window",
                               unit="s", check=non_negative,
                               expect="zero or positive"),
    "progress_interval": optional(float, 1.0, "seconds between progress lines", unit="s",
                                  check=positive, expect="positive"),
})

FIXED = {"run": RUN, "coupling": COUPLING, "network": NETWORK, "output": OUTPUT}


def parse_override(text: str) -> tuple[list[str], object]:
    """'a.b.c=value' -> (['a','b','c'], value); value read as TOML, or as a bare string."""
    if "=" not in text:
        raise CaseError(f"--set {text!r}: expected KEY=VALUE, e.g. coupling.scheme=serial-implicit")
    key, raw = text.split("=", 1)
    path = key.strip().split(".")
    if not all(path):
        raise CaseError(f"--set {text!r}: the key {key!r} has an empty part")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


def apply_overrides(case: dict, overrides: list[str]) -> dict:
    case = copy.deepcopy(case)
    for text in overrides:
        path, value = parse_override(text)
        node = case
        for part in path[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise CaseError(f"--set {text!r}: {part!r} is not a table")
            node = nxt
        node[path[-1]] = value
    return case


def validate_case(raw: dict, origin: str) -> dict:
    """Validate the whole case; return it with defaults filled in."""
    spec = Table({k: required(v) if k in ("run", "coupling") else optional(v, {})
                  for k, v in FIXED.items()},
                 open_keys=lambda key, value, where: value)
    case = validate(spec, raw, "", origin)
    names = case["coupling"]["participants"]
    if len(names) == 2 and names[0] == names[1]:
        raise CaseError(f"{origin}: coupling.participants names {names[0]!r} twice")
    for extra in set(case) - set(FIXED) - set(names):
        raise CaseError(f"{origin}: unknown key {extra!r}; expected one of: "
                        f"{', '.join(list(FIXED) + list(names))}")
    for name in names:
        if name in FIXED or name == "broker":
            raise CaseError(f"{origin}: coupling.participants: {name!r} is a reserved name")
        if name not in case:
            raise CaseError(f"{origin}: missing table [{name}] for the participant named in "
                            f"coupling.participants")
        section = case[name]
        if not isinstance(section, dict):
            raise CaseError(f"{origin}: [{name}] must be a table")
        case[name] = validate_section(section, name, origin)
    if case["coupling"]["scheme"] == "parallel-explicit" and case["coupling"]["window"] <= 0:
        raise CaseError(f"{origin}: coupling.window must be positive for the parallel-explicit "
                        f"scheme (both participants advance at once, so neither can propose it)")
    if not case["run"]["name"]:
        case["run"]["name"] = Path(origin).stem
    return case


def validate_section(section: dict, name: str, origin: str) -> dict:
    node = section.get("node")
    if node not in NODE_MODULES:
        raise CaseError(f"{origin}: {name}.node must be one of "
                        f"{', '.join(map(repr, NODE_MODULES))}, got {node!r}")
    module = importlib.import_module(NODE_MODULES[node])
    return module.validate_section(section, name, origin)


def load_case(path: str | Path, overrides: list[str] | None = None) -> dict:
    """Read, override and validate a case file; errors are CaseError naming file and key."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise CaseError(f"case file {str(path)!r} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"{path}: not valid TOML: {e}") from None
    return validate_case(apply_overrides(raw, overrides or []), str(path))
