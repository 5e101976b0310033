"""JAX's persistent compilation cache, as the CLI and the experiment scripts use it.

A compiled program is written to a folder on disk (JAX's ``jax_compilation_cache_dir``) and
a later process that compiles the same program on the same backend and jax version loads it
instead of compiling. Tracing and lowering still run (`fper_jax.program_cache` keeps the
sweep's compiled programs in a subfolder, which skips them too). A cache entry that cannot
be read (a corrupt or truncated file) never stops a run: JAX compiles the program anew, and `enable`
makes the process remove the unreadable entry so that the fresh one replaces it (JAX itself
would keep the bad file and warn on every launch).
"""

from __future__ import annotations

import glob
import os
import re
import threading
import warnings
from pathlib import Path

AUTO, OFF = "auto", "none"
HIT_EVENT = "/jax/compilation_cache/cache_hits"
_UNREADABLE = re.compile(r"Error reading persistent compilation cache entry for '([^']+)'")
_counts = {"hits": 0, "unreadable": 0}
_thread = threading.local()  # .hits: the hits recorded in this thread (JAX records them there)
_state: dict = {"folder": None, "listening": False, "showwarning": None}


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/fper_jax/jax``, or ``~/.cache/fper_jax/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "fper_jax" / "jax"


def resolve_dir(setting: str) -> Path | None:
    """The folder a ``compile_cache=`` setting names: ``auto`` the default, ``none`` None."""
    if setting == OFF:
        return None
    if setting == AUTO:
        return default_dir()
    return Path(setting).expanduser()


def check_writable(folder: Path) -> None:
    """Creates ``folder`` if needed and checks a file can be written there; raises OSError."""
    folder.mkdir(parents=True, exist_ok=True)
    probe = folder / f".write-test-{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()


def _on_event(event: str, **_) -> None:
    if event == HIT_EVENT:
        _counts["hits"] += 1
        _thread.hits = getattr(_thread, "hits", 0) + 1


def _showwarning(message, category, filename, lineno, file=None, line=None):
    """JAX's warning about an unreadable entry: drop the program's entries, count it."""
    found = _UNREADABLE.match(str(message))
    folder = _state["folder"]
    if found is None or folder is None:
        return _state["showwarning"](message, category, filename, lineno, file, line)
    _counts["unreadable"] += 1
    for path in Path(folder).glob(f"{glob.escape(found.group(1))}-*-cache"):
        path.unlink(missing_ok=True)
    return None


def enable(folder: Path) -> None:
    """Caches every program compiled from now on in ``folder`` (must be writable).

    Every program is written, however short its compile (JAX's default skips those under a
    second), so a second launch of the same command compiles nothing.
    """
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _state["folder"] = folder
    if not _state["listening"]:
        jax.monitoring.register_event_listener(_on_event)
        _state["showwarning"] = warnings.showwarning
        warnings.showwarning = _showwarning
        _state["listening"] = True


def disable() -> None:
    """No persistent cache for this process (JAX's default)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", None)
    _state["folder"] = None


def folder() -> Path | None:
    """The folder `enable` turned on, or None while the cache is off."""
    return _state["folder"]


def hits() -> int:
    """Programs loaded from the persistent cache in this process since `enable`."""
    return _counts["hits"]


def thread_hits() -> int:
    """Programs the calling thread has loaded from the persistent cache since `enable`."""
    return getattr(_thread, "hits", 0)


def unreadable() -> int:
    """Cache entries found unreadable (removed and compiled anew) since `enable`."""
    return _counts["unreadable"]
