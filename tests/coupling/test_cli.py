"""The command line: every docker-compose service command is one the CLI accepts."""
from __future__ import annotations

import json
import re

from broker.case import load_case
from broker.cli import build_parser

from .conftest import ROOT, assert_documented, cosim


def compose_commands() -> dict[str, list[str]]:
    """Each service's command, with ${VAR:-default} replaced by its default."""
    text = (ROOT / "docker-compose.yml").read_text()
    services, current = {}, None
    for line in text.splitlines():
        m = re.match(r"^  ([a-z_]+):\s*$", line)
        if m:
            current = m.group(1)
        m = re.match(r"^\s+command:\s*(\[.*\])\s*$", line)
        if m and current:
            cmd = json.loads(m.group(1))
            services[current] = [re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", c) for c in cmd]
    return services


def test_every_compose_service_command_is_accepted_by_the_cli():
    services = compose_commands()
    assert set(services) == {"broker", "fluid", "structure"}
    for name, cmd in services.items():
        assert cmd[0] == "cosim", name
        build_parser().parse_args(cmd[1:])          # raises SystemExit(2) if rejected
    case = load_case(ROOT / services["broker"][2])
    # The participants the compose file starts are exactly the case's, with matching nodes.
    started = {c[3]: c[1] for n, c in services.items() if n != "broker"}
    assert started == {p: case[p]["node"] for p in case["coupling"]["participants"]}


def test_keys_documents_every_table():
    proc = cosim("keys")
    assert proc.returncode == 0, proc.stderr
    for key in ("run.end_time", "coupling.scheme", "network.port", "output.flush_interval",
                "<participant>.partner", "coupling.exchange[].data", "<participant>.boxes[].kind"):
        assert key in proc.stdout


def test_help_for_each_command():
    for cmd in ("run", "broker", "fluid", "structure", "oscillator", "check", "keys"):
        proc = cosim(cmd, "--help")
        assert proc.returncode == 0 and "usage" in proc.stdout, cmd


def test_results_file_holds_the_manifest_and_the_documented_layout(tmp_path):
    import socket

    import h5py

    from broker.results import COUPLING_COLUMNS, read_status
    from .conftest import OSCILLATOR
    proc = cosim("run", OSCILLATOR, "--out", tmp_path, "--set", "run.end_time=0.05")
    assert proc.returncode == 0, proc.stderr
    with h5py.File(tmp_path / "results.h5", "r") as f:
        m = f["manifest"].attrs
        assert m["command"].startswith("cosim run ") and "run.end_time=0.05" in m["command"]
        assert json.loads(m["case"])["run"]["end_time"] == 0.05
        assert "[coupling]" in m["case_source"]
        assert m["host"] == socket.gethostname()
        versions = json.loads(m["versions"])
        assert {"cosim", "numpy", "numba", "h5py", "eclipse-zenoh"} <= set(versions)
        assert read_status(f) == "completed"
        for who in ("mass1", "mass2"):
            for col in COUPLING_COLUMNS:
                assert f[f"coupling/{who}/{col}"].shape == (5,)
        assert_documented(f)
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["state"] == "completed" and status["windows"] == 5
