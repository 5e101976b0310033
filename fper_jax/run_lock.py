"""An exclusive lock per run folder, held for the whole run.

A run (fresh or ``resume=``) holds ``fcntl.flock(LOCK_EX)`` on ``<run folder>/run.lock`` from
before it writes anything until it ends. The kernel drops the lock when its holder's process
dies (``kill -9`` included), so a lock left by a dead process is detected as free and taken
over; the file holds the holder's PID and host only so that a second process can name it.

A fresh run creates its folder with one ``mkdir`` (atomic: of two runs racing into the same
``out=``, exactly one creates it) and locks it before writing ``config.yaml``; the loser stops
with a `UsageError` naming the winner's PID. The lock is advisory and needs a file system with
working ``flock`` (local disks do; some network file systems do not).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from fper_jax.cli_config import UsageError

LOCK_FILE = "run.lock"
# How long a fresh run that lost the mkdir race waits for the winner to write its PID.
_HOLDER_WAIT_S = 2.0
_SHOWN = 200  # characters of a path shown in a message


def _cut(path: Path) -> str:
    text = str(path)
    return text if len(text) <= _SHOWN else text[:_SHOWN] + "..."


def _shown(path: Path) -> str:
    return repr(_cut(path))


def _holder(lock_path: Path) -> str:
    """Who holds ``lock_path``, as written by `hold` ("process 123 on host"), or "another
    process" when the file is empty or unreadable."""
    try:
        text = lock_path.read_text().strip()
    except OSError:
        text = ""
    pid, _, host = text.partition(" ")
    if not pid.isdigit():
        return "another process"
    return f"process {pid}" + (f" on {host}" if host else "")


def _try_lock(lock_path: Path) -> int | None:
    """An fd holding ``flock(LOCK_EX)`` on ``lock_path`` (created if missing), or None if
    another process holds it. Retries when the file was replaced while we waited (a holder
    removes it on release), so the fd always locks the file the path names."""
    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # locked an unlinked file: its holder released it; try the new one


def _os_error(key: str, folder: Path, e: OSError) -> UsageError:
    reason = e.strerror or type(e).__name__
    return UsageError(f"{key}={_shown(folder)}: cannot use this folder ({reason})")


@contextlib.contextmanager
def hold(folder: Path, create: bool, primary: bool = True) -> Iterator[None]:
    """Holds the run folder's lock for the ``with`` block.

    Args:
      folder: the run folder.
      create: a fresh run: create ``folder`` (its parents may exist), which must not exist.
        Otherwise (``resume=``) the folder exists and is only locked.
      primary: whether this process writes the run folder (process 0 of several); the others
        neither create nor lock it.

    Raises `UsageError` (one line) when the folder exists (``create``), is locked by another
    process (naming its PID), or cannot be created or opened (any `OSError`). A fresh folder
    that holds nothing but the lock when the block raises is removed again, so a run that
    fails before writing anything leaves nothing behind.
    """
    if not primary:
        yield
        return
    key = "out" if create else "resume"
    lock_path = folder / LOCK_FILE
    made_parents = []  # parents this call creates (removed again, if empty, on failure)
    if create:
        parent = folder.parent
        while not parent.exists() and parent != parent.parent:
            made_parents.append(parent)
            parent = parent.parent
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _os_error(key, folder, e) from None
        try:
            folder.mkdir()
        except FileExistsError:
            raise _taken(folder, lock_path) from None
        except OSError as e:
            raise _os_error(key, folder, e) from None
    try:
        fd = _try_lock(lock_path)
    except OSError as e:
        raise _os_error(key, folder, e) from None
    if fd is None:
        raise UsageError(
            f"{key}={_shown(folder)} is in use by {_holder(lock_path)}; "
            "wait for it to finish or stop it"
        )
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
    ok = False
    try:
        yield
        ok = True
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock_path)  # before the unlock: a waiter then retries the new file
        os.close(fd)
        if create and not ok:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty: nothing was written yet
                for parent in made_parents:  # innermost first
                    parent.rmdir()


def _is_held(lock_path: Path) -> bool | None:
    """Whether another process holds ``lock_path``'s lock; None if there is no lock file."""
    try:
        fd = os.open(lock_path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def _taken(folder: Path, lock_path: Path) -> UsageError:
    """The error for a fresh run whose ``out`` exists: in use by a live run, or left over.

    A folder that is still empty may have just been created by a racing run that has not
    locked it yet: wait up to `_HOLDER_WAIT_S` for its lock to appear.
    """
    deadline = time.monotonic() + _HOLDER_WAIT_S
    while True:
        try:
            held = _is_held(lock_path)
            empty = held is None and not any(folder.iterdir())
        except OSError:
            held, empty = None, False
        if held:
            return UsageError(
                f"out={_shown(folder)} is in use by {_holder(lock_path)}; "
                "wait for it to finish or stop it"
            )
        if not empty or time.monotonic() > deadline:
            return UsageError(
                f"out={_shown(folder)} already exists; pass resume={_cut(folder)} to "
                "continue it, or another out"
            )
        time.sleep(0.02)
