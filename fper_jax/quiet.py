"""The command line's filter for known, harmless third-party noise (not set for library users).

MuJoCo's MJX prints ``Failed to import warp`` on import, MuJoCo's C library warns that brax's
models use the deprecated ``settotalmass``, brax warns that it is not maintained, and XLA:CPU
logs a "Very slow compile?" banner. `known_noise` passes the process's stdout and stderr (the
file descriptors, so C-level output too) through a filter while the env is built and the
programs compile: every other line still appears at once. Python warnings of the same sources
are ignored (`ignore_noisy_warnings`).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
import warnings
from collections.abc import Iterator

NOISE_LINES = (
    r"Failed to import (mujoco_)?warp: No module named 'warp'.*",
    r"WARNING: compiler attribute 'settotalmass' is deprecated.*",
    r".*slow_operation_alarm\.cc.*",
    r".*Very slow compile\? If you want to file a bug.*",
    r"\*{10,}",  # the banner's frame
)
NOISE_WARNINGS = (
    r"Brax System, piplines and environments are not actively being maintained",
    r"jaxopt is no longer maintained",
)
_NOISE = re.compile("|".join(f"(?:{p})" for p in NOISE_LINES))


def is_noise(line: str) -> bool:
    return bool(_NOISE.fullmatch(line.strip()))


def filter_noise(text: str) -> str:
    """``text`` without the known noise lines (and the blank lines that follow them)."""
    kept, skip_blank = [], False
    for line in text.splitlines(keepends=True):
        if is_noise(line):
            skip_blank = True
            continue
        if skip_blank and not line.strip():
            continue
        skip_blank = False
        kept.append(line)
    return "".join(kept)


def ignore_noisy_warnings() -> None:
    """Ignores the known harmless Python warnings (call in the CLI only)."""
    for message in NOISE_WARNINGS:
        warnings.filterwarnings("ignore", message=message)
    warnings.filterwarnings("ignore", category=DeprecationWarning, module="jaxopt")


def _forward(read_fd: int, write_fd: int) -> None:
    """Copies lines from ``read_fd`` to ``write_fd`` until EOF, without the noise."""
    skip_blank, pending = False, b""
    with os.fdopen(read_fd, "rb", buffering=0) as source:
        while chunk := source.read(4096):
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for raw in lines:
                line = raw.decode(errors="replace")
                if is_noise(line) or (skip_blank and not line.strip()):
                    skip_blank = is_noise(line) or skip_blank
                    continue
                skip_blank = False
                os.write(write_fd, raw + b"\n")
        if pending and not is_noise(pending.decode(errors="replace")):
            os.write(write_fd, pending)


@contextlib.contextmanager
def known_noise() -> Iterator[None]:
    """Filters fd 1 and 2 through a pipe for the block: every line that is not known noise
    is passed on at once (so a long build is not silent), the noise is dropped."""
    streams = []
    for stream in (sys.stdout, sys.stderr):
        try:
            fd = stream.fileno()
        except (AttributeError, OSError, ValueError):  # not a real file (e.g. a test's buffer)
            continue
        stream.flush()
        read_fd, write_fd = os.pipe()
        original = os.dup(fd)
        thread = threading.Thread(target=_forward, args=(read_fd, original), daemon=True)
        thread.start()
        os.dup2(write_fd, fd)
        os.close(write_fd)
        streams.append((stream, fd, original, thread))
    try:
        yield
    finally:
        for stream, fd, original, thread in streams:
            stream.flush()
            os.dup2(original, fd)  # closes the pipe's last write end: the thread sees EOF
            thread.join(timeout=5)
            os.close(original)
