"""Process-level setup, done before JAX starts its backend: several hosts and the CPU's cores.

`start` is the first thing the CLI (`fper_jax.train.main`) does:

- **Several hosts** (one process per host, or several on one machine): where the standard
  ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` variables are set,
  it calls ``jax.distributed.initialize`` with them, so the same command runs on every host.
  On CPU the processes' collectives go through gloo (``jax_cpu_collectives_implementation``,
  the default in jax 0.10 and 0.11; set here so that a changed default does not break it).
  JAX aborts a process whose coordinator does not answer within 300 s, and the other
  processes when one is lost (at once for process 0, after a 100 s heartbeat timeout for the
  others); `exit_job` lets a process that stops on bad input go without waiting for them.
- **The CPU's cores**: the program's CPU backend gets one host device per core
  (``jax_num_cpu_devices``, which only the CPU backend reads), so that ``devices=0`` (all, the
  default) splits the runs over the cores. A user's own ``--xla_force_host_platform_device_count``
  in ``XLA_FLAGS`` or ``JAX_NUM_CPU_DEVICES`` is left as it is, ``devices=N`` gets N host devices
  (at most one per core), and a resumed folder from before run widths (whose runs were vmapped
  in one batch on one device) keeps one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from fper_jax.cli_config import UsageError

COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"
CLUSTER_ENV = (COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV)
FORCE_DEVICES_FLAG = "--xla_force_host_platform_device_count"
NUM_CPU_DEVICES_ENV = "JAX_NUM_CPU_DEVICES"
CPU_COLLECTIVES = "gloo"


class LaunchError(UsageError):
    """A multi-host setting that cannot be used (the message is one line; the CLI exits 2)."""


@dataclasses.dataclass(frozen=True)
class Cluster:
    """One process's place in a multi-process job (``jax.distributed.initialize``'s arguments).

    Attributes:
      coordinator_address: ``host:port`` of process 0's coordinator service.
      num_processes: processes in the job.
      process_id: this process, in [0, num_processes).
    """

    coordinator_address: str
    num_processes: int
    process_id: int


def _int_variable(environ: Mapping[str, str], name: str) -> int:
    text = environ[name].strip()
    try:
        return int(text)
    except ValueError:
        raise LaunchError(f"{name}={environ[name]!r} is not an integer") from None


def cluster_from_env(environ: Mapping[str, str]) -> Cluster | None:
    """The multi-process job the environment describes; None where none of the three
    ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` is set.

    Raises `LaunchError` (one line) when only some are set, or a value is malformed.
    """
    given = [name for name in CLUSTER_ENV if environ.get(name, "").strip()]
    if not given:
        return None
    missing = [name for name in CLUSTER_ENV if name not in given]
    if missing:
        raise LaunchError(
            f"{', '.join(given)} set but not {', '.join(missing)}: a multi-host run needs all "
            f"three of {', '.join(CLUSTER_ENV)}"
        )
    address = environ[COORDINATOR_ENV].strip()
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise LaunchError(f"{COORDINATOR_ENV}={address!r} is not host:port")
    num_processes = _int_variable(environ, NUM_PROCESSES_ENV)
    process_id = _int_variable(environ, PROCESS_ID_ENV)
    if num_processes < 1:
        raise LaunchError(f"{NUM_PROCESSES_ENV}={num_processes} is not allowed; expected >= 1")
    if not 0 <= process_id < num_processes:
        raise LaunchError(
            f"{PROCESS_ID_ENV}={process_id} is not allowed; expected 0 to {num_processes - 1}"
        )
    return Cluster(address, num_processes, process_id)


def cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _key_value(argv: Sequence[str], key: str) -> str | None:
    """The last ``key=value`` of ``argv`` (the CLI lets a later override win), or None."""
    values = [a.split("=", 1)[1] for a in argv if a.startswith(f"{key}=")]
    return values[-1] if values else None


def _saved_settings(folder: str) -> dict | None:
    """The ``config.yaml`` of a run folder to resume, or None where it cannot be read (the
    CLI then stops with its own message)."""
    import yaml

    try:
        saved = yaml.safe_load((Path(folder) / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    return saved if isinstance(saved, dict) else None


def cpu_devices(argv: Sequence[str], environ: Mapping[str, str], n_cores: int) -> int | None:
    """Host devices the CPU backend should have for the CLI arguments ``argv``; None: leave
    JAX's own count (one device, or the user's).

    None where ``XLA_FLAGS`` holds ``--xla_force_host_platform_device_count`` or
    ``JAX_NUM_CPU_DEVICES`` is set (the user's choice), and for ``resume=`` of a folder from
    before run widths (it ran on one device in one batch, and its floats depend on that).
    Otherwise ``devices=N`` (N >= 1) gives min(N, cores) and ``devices=0`` or no key one per
    core. A malformed value gives one per core; the CLI refuses it with its own message.
    """
    if FORCE_DEVICES_FLAG in environ.get("XLA_FLAGS", "") or environ.get(NUM_CPU_DEVICES_ENV):
        return None
    requested = _key_value(argv, "devices")
    resume = _key_value(argv, "resume")
    if resume is not None:
        saved = _saved_settings(resume)
        if saved is not None and "run_width" not in saved:
            return None
        requested = None if saved is None else str(saved.get("devices", 0))
    try:
        n = int(requested) if requested is not None else 0
    except ValueError:
        n = 0
    return min(n, n_cores) if n >= 1 else n_cores


def start(argv: Sequence[str], cpu_cores: bool = True, environ: Mapping[str, str] | None = None):
    """Sets up this process for the CLI arguments ``argv``; call before anything starts JAX's
    backend. Returns the `Cluster` it joined, or None for a single-process run.

    Args:
      argv: the CLI's ``key=value`` arguments (read: ``devices``, ``resume``).
      cpu_cores: give the CPU backend one host device per core (`cpu_devices`); the program
        itself does, a caller of ``main(argv)`` in its own process (e.g. a test) does not.
      environ: the environment (``os.environ`` when None).

    Raises `LaunchError` for malformed multi-host variables. Where the backend has already
    started, the device count stays as it is; a second call after ``jax.distributed`` is up
    does not initialize it again.
    """
    import jax

    environ = os.environ if environ is None else environ
    cluster = cluster_from_env(environ)
    if cpu_cores and (n := cpu_devices(argv, environ, cores())) is not None:
        # where the backend has started, its device count is fixed: leave it
        with contextlib.suppress(RuntimeError):
            jax.config.update("jax_num_cpu_devices", n)
    if cluster is not None and not jax.distributed.is_initialized():
        jax.config.update("jax_cpu_collectives_implementation", CPU_COLLECTIVES)
        jax.distributed.initialize(
            coordinator_address=cluster.coordinator_address,
            num_processes=cluster.num_processes,
            process_id=cluster.process_id,
        )
        print(
            f"process {jax.process_index()} of {jax.process_count()}: "
            f"{jax.local_device_count()} of {jax.device_count()} devices",
            file=sys.stderr,
        )
    return cluster


def barrier(name: str) -> None:
    """Waits until every process of a multi-process job reaches ``barrier(name)``; returns at
    once in a single-process run."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def exit_job(status: int) -> None:
    """Ends this process of a multi-process job at once with exit ``status``, without
    ``jax.distributed``'s shutdown barrier (which would wait, minutes, for peers that may be
    waiting for this process); its peers then stop on the lost connection. Returns at once
    in a single-process run (without importing jax where nothing has).
    """
    if "jax" not in sys.modules:
        return
    import jax

    if jax.distributed.is_initialized():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
