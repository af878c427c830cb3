"""Process entry for a participant node: arguments, signals, and one-line errors.

Every node program (fluid, structure, oscillator) is `node_main(kind, solve, argv)` where
`solve(participant, section)` runs the solver loop. Errors the user can act on (bad case,
dead peer, diverged solver) end the process with one line `cosim: error: ...` and a
non-zero status; the other processes are told through an ABORT message.
"""
from __future__ import annotations

import argparse
import signal
import sys
import traceback

from .participant import CouplingError, JoinRefused, Participant
from .schema import CaseError

EXIT_FAILURE = 1
EXIT_INTERRUPTED = 130


class Interrupted(Exception):
    pass


def node_arguments(parser: argparse.ArgumentParser, default_name: str) -> None:
    parser.add_argument("--name", default=default_name,
                        help=f"participant name in the case (default {default_name!r})")
    parser.add_argument("--run-id", default="default",
                        help="run id given by the broker (default 'default')")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447",
                        help="endpoint of the broker's Zenoh router (default tcp/127.0.0.1:7447)")
    parser.add_argument("--listen", default="tcp/127.0.0.1:0",
                        help="where to accept direct links from the other participant "
                             "(default tcp/127.0.0.1:0; use tcp/0.0.0.0:0 across hosts)")
    parser.add_argument("--join-timeout", type=float, default=60.0,
                        help="seconds to wait for the broker (default 60)")


def _on_sigterm(signum, frame):
    raise Interrupted(f"signal {signum}")


def node_main(kind: str, solve, args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _on_sigterm)
    p = None
    try:
        p = Participant(args.name, kind, run_id=args.run_id, connect=[args.connect],
                        listen=[args.listen], join_timeout=args.join_timeout)
        section = p.join()
        solve(p, section)
        p.finalize()
        return 0
    except (KeyboardInterrupt, Interrupted):
        if p is not None:
            p.abort(f"{args.name} was interrupted")
        print(f"cosim: {args.name}: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except JoinRefused as e:   # nothing to stop: this process never took part
        print(f"cosim: error: {e}", file=sys.stderr, flush=True)
        if p is not None:
            p.close()
        return EXIT_FAILURE
    except (CaseError, CouplingError, ConnectionError, ValueError, RuntimeError, KeyError) as e:
        # Solver errors are known by class name so this module imports no solver.
        known = isinstance(e, (CaseError, CouplingError, ConnectionError)) or \
            any(c.__name__ in ("BackendError", "FluidDivergence") for c in type(e).__mro__)
        if not known:
            traceback.print_exc()
        message = str(e) if known else f"{args.name} failed: {type(e).__name__}: {e}"
        if p is not None:
            p.abort(message)
        print(f"cosim: error: {message}", file=sys.stderr, flush=True)
        return EXIT_FAILURE
    except Exception as e:  # noqa: BLE001 - any crash must still stop the others
        traceback.print_exc()
        message = f"{args.name} crashed: {type(e).__name__}: {e}"
        if p is not None:
            p.abort(message)
        print(f"cosim: error: {message}", file=sys.stderr, flush=True)
        return EXIT_FAILURE
