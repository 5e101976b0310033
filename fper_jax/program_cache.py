"""A sweep's compiled programs kept on disk, so that a second launch neither traces nor compiles.

JAX's persistent compilation cache (`fper_jax.compile_cache`) saves the XLA compile, but a
launch still traces and lowers every program in Python first (for MJX halfcheetah tens of
seconds). Here each compiled program (a ``jax.stages.Compiled``) is serialized whole, with
``jax.experimental.serialize_executable``, into ``<compile cache folder>/programs/<key>.bin``
and loaded on the next launch instead of being traced. The key covers everything that
determines the program: the program's name, the static `TrainConfig`, the padded runs count,
the devices (platform, kind, ids) and process count, the jax / jaxlib / flax / optax / brax /
mujoco / numpy versions, the Python version, the jax flags and ``XLA_FLAGS`` that change the
program, and a hash of this package's sources; any change gives another key (old entries are
left in place). Multi-process runs do not use it. An entry starts with the SHA-256 of its
payload, so a truncated or damaged file is recognised before XLA reads it: it is removed and
the program traced and compiled anew, never a crash. ``compile_cache=none`` turns this cache
off with JAX's.

Only a program XLA has just compiled is stored (`compile_program`). One that JAX's persistent
cache supplied is a deserialized executable, and serializing that again loses kernels on
XLA:CPU (jax 0.10: the reloaded copy fails at its first call with "Function
convert_add_fusion not found"); such a program is used but not stored, so that config traces
again on its next launch.

Like JAX's own cache, an entry is trusted code: loading it runs what it holds. Keep the folder
as private as the rest of ``~/.cache``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

FORMAT = 2  # bump when the entry layout changes (2: no re-serialized JAX-cache programs)
SUBFOLDER = "programs"
_PACKAGES = ("jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx", "numpy")
_JAX_FLAGS = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_rank_promotion",
    "jax_threefry_partitionable",
    "jax_default_prng_impl",
    "jax_disable_jit",
)
_counts = {"loaded": 0, "traced": 0, "stored": 0, "unreadable": 0}


def folder() -> Path | None:
    """``programs/`` inside the compile cache folder, or None while that cache is off and in
    a multi-process run (whose executables span other processes' devices)."""
    from fper_jax import compile_cache

    base = compile_cache.folder()
    if base is None:
        return None
    import jax

    return None if jax.process_count() > 1 else Path(base) / SUBFOLDER


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 over this package's Python sources (relative path and bytes of each file)."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def program_key(name: str, config: Any, n_runs: int, devices: Any) -> str:
    """The cache key (hex SHA-256) of program ``name`` of a sweep.

    Args:
      name: which program ("init", "train_block", "evaluate").
      config: the static `TrainConfig` (its ``repr`` names every field).
      n_runs: the runs axis length the program is compiled for (padded).
      devices: the devices it runs on (e.g. ``mesh.devices.flat``).
    """
    import jax

    described = dict(
        format=FORMAT,
        name=name,
        config=repr(config),
        n_runs=int(n_runs),
        devices=[(d.platform, d.device_kind, d.id) for d in devices],
        processes=jax.process_count(),
        versions={p: _version(p) for p in _PACKAGES},
        python=platform.python_version(),
        flags={f: str(getattr(jax.config, f, None)) for f in _JAX_FLAGS},
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        sources=source_digest(),
    )
    return hashlib.sha256(json.dumps(described, sort_keys=True).encode()).hexdigest()


def _path(key: str) -> Path | None:
    base = folder()
    return None if base is None else base / f"{key}.bin"


def _initialize_lapack() -> None:
    """Loads XLA:CPU's LAPACK kernels, which a traced linalg op would have loaded: a loaded
    MJX program calls them (``lapack_spotrf_ffi``, the solver's Cholesky) and crashed the
    process (SIGSEGV) without. `jax.export` does the same before running a deserialized
    program."""
    try:
        from jax._src.lax import linalg

        linalg.initialize_lapack()
    except (ImportError, AttributeError):  # another jax layout: initialize as jaxlib does
        try:
            from jaxlib import lapack

            lapack._lapack.initialize()
        except (ImportError, AttributeError):  # no LAPACK module: nothing to initialize
            pass


def load(key: str, devices: Any) -> Any | None:
    """The ``jax.stages.Compiled`` stored under ``key``, loaded onto ``devices``; None when
    there is none, the cache is off, or the entry cannot be read (it is then removed)."""
    path = _path(key)
    if path is None or not path.is_file():
        return None
    try:
        from jax.experimental import serialize_executable

        data = path.read_bytes()
        checksum, payload = data[:32], data[32:]
        if hashlib.sha256(payload).digest() != checksum:
            raise ValueError("checksum mismatch")
        executable, in_tree, out_tree = pickle.loads(payload)
        _initialize_lapack()
        compiled = serialize_executable.deserialize_and_load(
            executable, in_tree, out_tree, execution_devices=list(devices)
        )
    except Exception:  # a damaged or foreign entry: compile anew instead
        _counts["unreadable"] += 1
        path.unlink(missing_ok=True)
        return None
    _counts["loaded"] += 1
    return compiled


def store(key: str, compiled: Any) -> bool:
    """Writes ``compiled`` under ``key`` (atomically); False where it cannot be serialized
    (e.g. a program with host callbacks) or written. Never raises."""
    path = _path(key)
    if path is None:
        return False
    try:
        from jax.experimental import serialize_executable

        payload = pickle.dumps(serialize_executable.serialize(compiled))
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
        partial.write_bytes(hashlib.sha256(payload).digest() + payload)
        os.replace(partial, path)
    except Exception as e:  # the run goes on; the next launch traces again
        print(f"program cache: not stored ({type(e).__name__})", file=sys.stderr)
        return False
    _counts["stored"] += 1
    return True


def compile_program(lowered: Any) -> tuple[Any, bool]:
    """``(lowered.compile(), fresh)``: ``fresh`` is False where JAX's persistent cache
    supplied the program (it must then not be `store`d)."""
    from fper_jax import compile_cache

    before = compile_cache.thread_hits()
    compiled = lowered.compile()
    return compiled, compile_cache.thread_hits() == before


def count_traced() -> None:
    """Records that a program was traced and lowered (a cache miss, or the cache off)."""
    _counts["traced"] += 1


def counts() -> dict[str, int]:
    """Programs ``loaded``, ``traced``, ``stored`` and found ``unreadable`` in this process."""
    return dict(_counts)
