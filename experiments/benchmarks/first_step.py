"""Seconds from launching ``python -m fper_jax.train ...`` to its first finished chunk.

The CLI rewrites ``metrics.csv`` after every chunk, at the moment its progress bar first shows a
nonzero step count, so the time until that file appears is the time a user waits for the first
progress line. Each launch is a fresh process with its own run folder; ``--launches 2`` runs the
same command twice against one compilation-cache folder (cold, then warm). The process is
stopped once the first chunk is in (``--finish`` lets it run to the end).

Usage::

    python experiments/benchmarks/first_step.py --cache /tmp/cc -- env=halfcheetah \
        total_steps=2000 seeds=1 eval_every=1000 variant=fper
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def first_chunk_seconds(argv: list[str], out: Path, finish: bool, limit: float) -> float | None:
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fper_jax.train", *argv, f"out={out}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    seconds = None
    try:
        while time.perf_counter() - start < limit and proc.poll() is None:
            if (out / "metrics.csv").exists():
                seconds = time.perf_counter() - start
                break
            time.sleep(0.2)
        if seconds is None and (out / "metrics.csv").exists():
            seconds = time.perf_counter() - start
        if finish:
            proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=None, help="compile_cache folder (default: a new one)")
    parser.add_argument("--launches", type=int, default=2)
    parser.add_argument("--finish", action="store_true")
    parser.add_argument("--limit", type=float, default=1800.0, help="seconds before giving up")
    parser.add_argument("argv", nargs="*", help="CLI key=value arguments")
    args = parser.parse_args()
    cache = args.cache or tempfile.mkdtemp(prefix="fper-cc-")
    root = Path(tempfile.mkdtemp(prefix="fper-first-step-"))
    print(f"command: python -m fper_jax.train {' '.join(args.argv)} compile_cache={cache}")
    print(f"load before: {os.getloadavg()[0]:.2f}")
    for i in range(args.launches):
        argv = [*args.argv, f"compile_cache={cache}"]
        seconds = first_chunk_seconds(argv, root / f"run{i}", args.finish, args.limit)
        shown = "did not finish a chunk" if seconds is None else f"{seconds:.1f} s"
        print(
            f"launch {i + 1}: first chunk after {shown} (load {os.getloadavg()[0]:.2f})", flush=True
        )


if __name__ == "__main__":
    main()
