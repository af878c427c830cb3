"""A run's output folder: who may write it, and what replacing an earlier run removes.

A folder belongs to one run at a time. The process that starts a run (the launcher, or a
broker started alone) takes an exclusive `flock` on `<out>/.cosim.lock` and writes its pid,
host and run id into it; the lock is released by the kernel however that process ends, so
a lock left behind by a killed run is recognised as stale without guessing from pids. The
launcher's broker inherits the locked descriptor (`COSIM_OUT_LOCK_FD`), so the folder stays
taken while the broker still writes, even if the launcher was killed.

A folder that holds an earlier run's results is refused unless the user says `--overwrite`;
a folder in use by a running run is refused whatever the flag.
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
from datetime import datetime
from pathlib import Path

LOCK_NAME = ".cosim.lock"
LOCK_FD_ENV = "COSIM_OUT_LOCK_FD"
# What a run writes into its folder; --overwrite removes exactly these and nothing else.
RUN_FILES = ("results.h5", "status.json", "processes.json")
RUN_FOLDERS = ("logs", "plots")


class OutputFolderError(Exception):
    """The output folder cannot be used for this run; the message says why and what to do."""


def _describe_holder(info: dict) -> str:
    bits = [f"run {info['run_id']!r}" if info.get("run_id") else "another run"]
    who = [f"pid {info['pid']}" if info.get("pid") else "",
           f"on {info['host']}" if info.get("host") and info["host"] != socket.gethostname()
           else "", f"since {info['started']}" if info.get("started") else ""]
    return " ".join(bits + [w for w in who if w])


def _read_info(path: Path) -> dict:
    try:
        return json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}


def earlier_run(out: Path) -> str | None:
    """A description of the run whose results are in `out`, or None if there are none."""
    found = [n for n in RUN_FILES if (out / n).exists()]
    if not found:
        return None
    status = _read_info(out / "status.json")
    state = status.get("state")
    return f"{', '.join(found)}" + (f" of a run that {state}" if state else "")


class OutputLock:
    """The exclusive right to write one output folder, held for the life of a descriptor."""

    def __init__(self, out: Path, fd: int):
        self.out, self.fd = out, fd

    @classmethod
    def claim(cls, out: Path, *, run_id: str, overwrite: bool) -> "OutputLock":
        """Create `out` if needed and lock it; refuse a folder in use, and one holding an
        earlier run's results unless `overwrite` (then remove those results)."""
        out = Path(out)
        try:
            out.mkdir(parents=True, exist_ok=True)
            fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise OutputFolderError(f"cannot use the output folder {str(out)!r}: "
                                    f"{e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe_holder(_read_info(out / LOCK_NAME))
            os.close(fd)
            raise OutputFolderError(f"the output folder {str(out)!r} is in use by {holder}; "
                                    f"choose another --out (a running run's folder is never "
                                    f"replaced, even with --overwrite)") from None
        lock = cls(out, fd)
        try:
            previous = earlier_run(out)
            if previous and not overwrite:
                raise OutputFolderError(f"the output folder {str(out)!r} already holds "
                                        f"{previous}; choose another --out, or give "
                                        f"--overwrite to replace it")
            if previous or overwrite:
                lock._remove_earlier_run()
            lock._write_info(run_id)
        except BaseException:
            lock.release()
            raise
        return lock

    @classmethod
    def inherited(cls, out: Path) -> "OutputLock | None":
        """The lock a launcher passed down (its descriptor number in COSIM_OUT_LOCK_FD), if
        it is really a held lock on this folder's lock file."""
        raw = os.environ.get(LOCK_FD_ENV)
        if not raw:
            return None
        try:
            fd = int(raw)
            if os.fstat(fd).st_ino != os.stat(Path(out) / LOCK_NAME).st_ino:
                return None
        except (ValueError, OSError):
            return None
        return cls(Path(out), fd)

    def _remove_earlier_run(self) -> None:
        for name in RUN_FILES:
            try:
                (self.out / name).unlink()
            except FileNotFoundError:
                pass
        for name in RUN_FOLDERS:
            shutil.rmtree(self.out / name, ignore_errors=True)

    def _write_info(self, run_id: str) -> None:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "run_id": run_id,
                "started": datetime.now().isoformat(timespec="seconds")}
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, (json.dumps(info) + "\n").encode(), 0)

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)   # closing the last descriptor releases the flock
            except OSError:
                pass
            self.fd = None
