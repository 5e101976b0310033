"""Launches a multi-process JAX job on localhost, as several hosts would run it (for tests).

Each process is ``python -m fper_jax.train <argv>`` with the standard
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` variables, a coordinator
on a free port of 127.0.0.1 and its own forced host devices. Every process is the leader of its
own process group; at the deadline, when one process fails, when the caller's ``stop_when``
says so, or if the caller is interrupted, every group still alive is killed, so no process is
left behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Finished:
    """What one process of the job did.

    Attributes:
      process_id: its ``JAX_PROCESS_ID``.
      returncode: its exit status; negative: killed by that signal.
      stdout, stderr: its output.
      killed: True where the launcher killed it (deadline, or another process failed).
    """

    process_id: int
    returncode: int
    stdout: str
    stderr: str
    killed: bool


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def group_alive(pgid: int) -> bool:
    """Whether any process of process group ``pgid`` still exists (zombies included)."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def kill_group(process: subprocess.Popen) -> None:
    """SIGKILL to the process group that ``process`` leads (started with a new session)."""
    with contextlib.suppress(ProcessLookupError):  # none left
        os.killpg(process.pid, signal.SIGKILL)


def launch(
    argv: Sequence[str],
    n_processes: int,
    devices_per_process: int,
    timeout_s: float,
    process_ids: Sequence[int] | None = None,
    extra_env: Mapping[str, str] | None = None,
    argv_of: Mapping[int, Sequence[str]] | None = None,
    stop_when: Callable[[], bool] | None = None,
) -> tuple[list[Finished], list[int]]:
    """Runs the CLI as an ``n_processes``-process job on localhost; returns each launched
    process's `Finished` (by process id) and their process-group ids (for `group_alive`).

    Args:
      argv: the CLI's ``key=value`` arguments, the same for every process.
      n_processes: ``JAX_NUM_PROCESSES``.
      devices_per_process: forced host devices of each process (``XLA_FLAGS``).
      timeout_s: the deadline for the whole job, after which every process is killed.
      process_ids: the processes to start (default all); leave one out to make a job whose
        peer never comes.
      extra_env: more environment variables for every process.
      argv_of: other arguments for some process ids (e.g. to make one fail).
      stop_when: polled every 0.2 s while the job runs; once it returns True every process
        still alive is killed (e.g. "the first checkpoint is on disk", for a resume test).
    """
    port = free_port()
    process_ids = range(n_processes) if process_ids is None else process_ids
    base_env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices_per_process}",
        "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}",
        "JAX_NUM_PROCESSES": str(n_processes),
        **(extra_env or {}),
    }
    with tempfile.TemporaryDirectory(prefix="fper_jax_cluster_") as logs:
        processes, files, killed = {}, {}, set()
        try:
            for pid in process_ids:
                out = open(Path(logs) / f"{pid}.out", "w+")  # noqa: SIM115 (closed below)
                err = open(Path(logs) / f"{pid}.err", "w+")  # noqa: SIM115
                files[pid] = (out, err)
                args = list(argv if argv_of is None or pid not in argv_of else argv_of[pid])
                processes[pid] = subprocess.Popen(
                    [sys.executable, "-m", "fper_jax.train", *args],
                    cwd=REPO,
                    env={**base_env, "JAX_PROCESS_ID": str(pid)},
                    stdout=out,
                    stderr=err,
                    stdin=subprocess.DEVNULL,
                    start_new_session=True,  # its own process group, killed as one
                )
            deadline = time.monotonic() + timeout_s
            while any(p.poll() is None for p in processes.values()):
                failed = any(p.poll() not in (None, 0) for p in processes.values())
                if failed or time.monotonic() > deadline or (stop_when and stop_when()):
                    break
                time.sleep(0.2)
        finally:  # deadline, a failed process, or the caller interrupted: kill what is left
            for pid, process in processes.items():
                if process.poll() is None:
                    killed.add(pid)
                kill_group(process)
                process.wait()
        finished = []
        for pid, process in processes.items():
            out, err = files[pid]
            out.seek(0)
            err.seek(0)
            finished.append(
                Finished(pid, process.returncode, out.read(), err.read(), pid in killed)
            )
            out.close()
            err.close()
    return finished, [p.pid for p in processes.values()]
