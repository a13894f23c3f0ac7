"""The lock a trainer holds on its run's checkpoint folder for the whole run, and the probes that
readers (the CLI, the sweep, checkpoint recovery) use to see whether a folder is in use.

The lock is an flock on `.NAME.lock` beside the checkpoint folder, which records the holder's
PID; the kernel drops it when its holder dies, so a stale lock is simply taken over. Standard
library only (no torch), so any layer may probe it.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from pathlib import Path


class RunLockedError(RuntimeError):
    """Another live process holds the lock of a checkpoint (a trainer writing it); one line."""


def lock_file(path: str | Path) -> Path:
    """The lock file of checkpoint folder `path`: `.NAME.lock` beside it (in the run folder)."""
    path = Path(path)
    return path.parent / f".{path.name}.lock"


def _holder_pid(fd: int) -> int | None:
    try:
        return int(json.loads(os.pread(fd, 4096, 0).decode())["pid"])
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
        return None


def lock_holder(path: str | Path) -> int | None:
    """The PID of the live process holding checkpoint `path`'s RunLock (-1 if it is held but the
    PID unreadable), or None when nobody holds it. A lock whose holder died is free: the kernel
    drops an flock with its process."""
    try:
        fd = os.open(lock_file(path), os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _holder_pid(fd)
        return -1 if pid is None else pid
    finally:
        os.close(fd)  # also drops the shared lock taken to probe
    return None


def in_use_message(folder: str | Path, pid: int | None) -> str:
    """The one line that refuses a run folder another trainer (PID pid, if known) holds."""
    if pid is None or pid < 0:
        return (f"{folder} is in use by another trainer; wait for it to finish, or choose another "
                "--out")
    return (f"{folder} is in use by another trainer (PID {pid}); wait for it to finish, stop it "
            f"(kill {pid}), or choose another --out")


class RunLock:
    """The exclusive lock a trainer holds on its checkpoint folder for the whole run (flock on
    `.NAME.lock`, which records the holder's PID). The kernel releases it when the holder dies,
    so a stale lock is simply taken over."""

    def __init__(self, path: str | Path):
        self.file = lock_file(path)
        self._fd: int | None = None

    def acquire(self, wait_s: float = 1.0) -> int | None:
        """Take the lock, retrying for wait_s (a reader may probe it for a moment); raises
        RunLockedError naming the holder's PID. Returns the PID of a previous holder that died
        without releasing it (a taken-over stale lock), else None."""
        fd = os.open(self.file, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() < deadline:
                    time.sleep(0.05)
                    continue
                pid = _holder_pid(fd)
                os.close(fd)
                raise RunLockedError(in_use_message(self.file.parent, pid)) from None
        stale = _holder_pid(fd)  # release() empties the file: a PID left means its holder died
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "since": time.time()}).encode(), 0)
        self._fd = fd
        return stale if stale != os.getpid() else None

    def release(self) -> None:
        """Drop the lock (idempotent)."""
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __del__(self) -> None:  # a trainer dropped without run() must not keep its folder locked
        try:
            self.release()
        except OSError:
            pass
