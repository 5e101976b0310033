"""Seconds from launching ``python -m fper_jax.train ...`` to its first progress line.

The CLI runs under a pseudo-terminal, so its progress bar renders live as a user sees it; the
time until the bar first shows a nonzero step count (e.g. ``    100/2,000``) is the time a
user waits for the first progress line (and the CPU seconds the launch had used by then, a
measure less sensitive to other load). Also timed: the first ``metrics.csv``, written once the
first chunk's training *and* evaluation are done. Each launch is a fresh process with its own
run folder; ``--launches 2`` runs the same command twice against one compilation-cache folder
(cold, then warm: the second loads the compiled programs). The process is stopped once both
moments have passed (``--finish`` lets it run to the end).

Usage::

    python experiments/benchmarks/first_step.py --cache /tmp/cc -- env=halfcheetah \
        total_steps=2000 seeds=1 eval_every=1000 variant=fper
"""

from __future__ import annotations

import argparse
import os
import pty
import re
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROGRESS = re.compile(rb"(\d[\d,]*)/\d[\d,]* ")  # the bar's "done/total" steps

# ``python -m fper_jax.train`` with `fper_jax.programs.compile_threads` fixed at N (argv[1]):
# the module is patched as it is imported, so the CLI imports everything in its own order.
FIXED_THREADS = """
import importlib.util, runpy, sys
threads = int(sys.argv.pop(1))
class Patch:
    def find_spec(self, name, path=None, target=None):
        if name != "fper_jax.programs":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module
        def exec_module(module):
            run(module)
            module.compile_threads = lambda *args, **kwargs: threads
        spec.loader.exec_module = exec_module
        return spec
sys.meta_path.insert(0, Patch())
runpy.run_module("fper_jax.train", run_name="__main__", alter_sys=True)
"""


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far, all its threads (Linux), or None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def first_progress_seconds(
    argv: list[str], out: Path, finish: bool, limit: float, compile_threads: int | None = None
) -> tuple[float | None, float | None, float | None, str]:
    """(seconds to the first nonzero progress line, seconds to the first metrics.csv, the
    launch's CPU seconds at its first progress line, the output's tail) of one launch;
    ``compile_threads`` fixes `fper_jax.programs.compile_threads` (None: the CLI's own)."""
    leader, follower = pty.openpty()
    start = time.perf_counter()
    launcher = ["-m", "fper_jax.train"]
    if compile_threads is not None:
        launcher = ["-c", FIXED_THREADS, str(compile_threads)]
    proc = subprocess.Popen(
        [sys.executable, *launcher, *argv, f"out={out}"],
        stdin=subprocess.DEVNULL,
        stdout=follower,
        stderr=follower,
        env=dict(os.environ, COLUMNS="120"),
    )
    os.close(follower)
    progress = metrics = cpu = None
    output = b""
    try:
        while time.perf_counter() - start < limit:
            ready, _, _ = select.select([leader], [], [], 0.05)
            if ready:
                try:
                    chunk = os.read(leader, 65536)
                except OSError:  # the process closed the terminal
                    chunk = b""
                if not chunk and proc.poll() is not None:
                    break
                output = (output + chunk)[-20000:]
                if progress is None and any(
                    int(m.group(1).replace(b",", b"")) > 0 for m in PROGRESS.finditer(output)
                ):
                    progress = time.perf_counter() - start
                    cpu = cpu_seconds(proc.pid)
            if metrics is None and (out / "metrics.csv").exists():
                metrics = time.perf_counter() - start
            if progress is not None and metrics is not None and not finish:
                break
            if proc.poll() is not None and not ready:
                break
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        os.close(leader)
    tail = re.sub(rb"\x1b\[[0-9;?]*[A-Za-z]", b"", output).decode(errors="replace")
    return progress, metrics, cpu, tail[-600:]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=None, help="compile_cache folder (default: a new one)")
    parser.add_argument("--launches", type=int, default=2)
    parser.add_argument("--finish", action="store_true")
    parser.add_argument("--limit", type=float, default=1800.0, help="seconds before giving up")
    parser.add_argument(
        "--compile-threads",
        type=int,
        default=None,
        help="fix the CLI's compile threads (programs.compile_threads) at N, for a baseline",
    )
    parser.add_argument("argv", nargs="*", help="CLI key=value arguments")
    args = parser.parse_args()
    cache = args.cache or tempfile.mkdtemp(prefix="fper-cc-")
    root = Path(tempfile.mkdtemp(prefix="fper-first-step-"))
    print(f"command: python -m fper_jax.train {' '.join(args.argv)} compile_cache={cache}")
    if args.compile_threads is not None:
        print(f"compile threads fixed at {args.compile_threads}")
    print(f"load before: {os.getloadavg()[0]:.2f}")
    for i in range(args.launches):
        argv = [*args.argv, f"compile_cache={cache}"]
        progress, metrics, cpu, tail = first_progress_seconds(
            argv, root / f"run{i}", args.finish, args.limit, args.compile_threads
        )
        shown = ["none" if s is None else f"{s:.1f} s" for s in (progress, metrics, cpu)]
        print(
            f"launch {i + 1}: first progress line after {shown[0]} ({shown[2]} CPU), first "
            f"chunk with its evaluation (metrics.csv) after {shown[1]} "
            f"(load {os.getloadavg()[0]:.2f})",
            flush=True,
        )
        if progress is None:
            print(tail, flush=True)


if __name__ == "__main__":
    main()
