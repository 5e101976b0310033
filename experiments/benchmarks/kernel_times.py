"""Device time of each kernel of the CartPole train step, from a profiler trace.

What is measured
----------------
The program is `roofline.py`'s: the sweep `fper_jax.loop.make_sweep` compiles for the
throughput benchmark's CartPole setting, at R runs (``--runs``), on either replay path
(``--replay-kernels``). After a warm-up call, ``--calls`` calls of ``--steps`` train steps run
under `jax.profiler.trace` (a Perfetto trace). The device events of the trace are summed by
kernel (the event's name: a fusion's kernel is named for its HLO instruction; its ``hlo_op``
may name the command buffer, a CUDA graph, that launched it):

* launches and µs of device time per train step, and µs per launch;
* the step part of each instruction (its source line, as `roofline.kernels_by_part` reads it);
* per step: the wall time of the timed calls, the device-busy time (the sum of the kernels'
  times), and the rest: the device idle between kernels (launch gaps, host work).

Events of a host backend (XLA:CPU) are the thunks of its host threads, not kernels: the table
is then a smoke test of the script, not a GPU profile.

Usage::

    python experiments/benchmarks/kernel_times.py --runs 1 --replay-kernels pallas
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import re
import tempfile
import time
from collections import defaultdict
from typing import Any

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import roofline

from fper_jax import envs, loop
from fper_jax.config import TracedConfig
from fper_jax.hparams import HParams


def instruction_parts(hlo: str) -> dict[str, str]:
    """{HLO instruction name: its step part} for every instruction of ``hlo`` with a source
    line (a fusion's own, else its fused computation's root's)."""
    computations = roofline.split_computations(hlo)
    frames = roofline.source_files(hlo)
    parts = {}
    for lines in computations.values():
        for line in lines:
            parsed = roofline.parse_instruction(line)
            if parsed is None:
                continue
            opcode, rest = parsed
            frame = roofline._FRAME.search(line)
            if frame is None and opcode == "fusion":
                root = roofline.fused_root(computations, rest)
                frame = roofline._FRAME.search(root) if root else None
            name = roofline.instruction_name(line)
            path = frames.get(int(frame.group(1))) if frame else None
            parts[normal(name)] = roofline.part_of(path)
    return parts


def normal(name: str) -> str:
    """An HLO instruction's name as kernel names spell it (``.`` and ``-`` as ``_``)."""
    return re.sub(r"[.\-]", "_", name)


def trace_events(log_dir: str) -> tuple[list[dict], dict[int, str], dict[tuple, str]]:
    """(complete events, {pid: process name}, {(pid, tid): thread name}) of the Perfetto trace
    under ``log_dir``."""
    paths = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not paths:
        raise RuntimeError(f"no perfetto_trace.json.gz under {log_dir}")
    with gzip.open(paths[0], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {
        e["pid"]: e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    threads = {
        (e["pid"], e.get("tid")): e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    return [e for e in events if e.get("ph") == "X" and "dur" in e], names, threads


def device_pids(processes: dict[int, str]) -> set[int]:
    """The trace's processes of a device (named for a GPU or TPU)."""
    return {pid for pid, name in processes.items() if re.search(r"GPU|TPU|device", name)}


def device_kernels(
    events: list[dict], processes: dict[int, str], threads: dict[tuple, str]
) -> list[tuple[str, float]]:
    """(kernel, µs) of every event on a device's streams (threads named ``Stream`` of a process
    named for a GPU or TPU; the derived ``XLA Ops`` / ``XLA Modules`` lines repeat them); with
    no such process (a host backend), of every event that names an HLO op."""
    device = device_pids(processes)
    picked = []
    for e in events:
        op = e.get("args", {}).get("hlo_op")
        if device:
            thread = threads.get((e["pid"], e.get("tid")), "")
            if e["pid"] not in device or not thread.startswith("Stream"):
                continue
        elif not op:
            continue
        # a device event's name is its kernel's; its hlo_op may be the command buffer (CUDA
        # graph) that launched it
        picked.append((normal(e["name"] if device else op), float(e["dur"])))
    return picked


def thread_summary(
    events: list[dict], processes: dict[int, str], threads: dict[tuple, str]
) -> list[tuple[str, str, int, float]]:
    """(process, thread, events, total µs) of every thread of the trace, busiest first."""
    totals: dict[tuple, list] = defaultdict(lambda: [0, 0.0])
    for e in events:
        key = (processes.get(e["pid"], str(e["pid"])), threads.get((e["pid"], e.get("tid")), ""))
        totals[key][0] += 1
        totals[key][1] += float(e["dur"])
    return sorted(((*k, n, us) for k, (n, us) in totals.items()), key=lambda r: -r[3])


def profile(
    runs: int, steps: int, calls: int, replay_kernels: str, hlo_dir: str | None = None
) -> dict[str, Any]:
    """Wall and per-kernel device µs per train step of ``runs`` CartPole runs (the sweep's
    optimized HLO written to ``hlo_dir``, if given)."""
    config = roofline.cartpole_config(steps, replay_kernels)
    env = envs.make("cartpole")
    init, run = loop.make_sweep(config, env=env, eval_env=benchtools.null_env(env.spec))
    hp = HParams.create(TracedConfig(), roofline.VARIANT, roofline.MU)
    hps = jax.tree.map(lambda x: jax.numpy.broadcast_to(x, (runs, *x.shape)), hp)
    states = init(jax.random.split(jax.random.PRNGKey(0), runs), hps)
    hlo = run.lower(states, hps, steps).compile().as_text()
    if hlo_dir:
        os.makedirs(hlo_dir, exist_ok=True)
        with open(os.path.join(hlo_dir, f"sweep_R{runs}_{replay_kernels}.hlo.txt"), "w") as f:
            f.write(hlo)
    states = benchtools.block(run(states, hps, steps)[0])  # compile and warm
    with tempfile.TemporaryDirectory() as log_dir:
        with jax.profiler.trace(log_dir, create_perfetto_trace=True):
            start = time.perf_counter()
            for _ in range(calls):
                states = run(states, hps, steps)[0]
            benchtools.block(states)
            wall = time.perf_counter() - start
        events, processes, threads = trace_events(log_dir)
    per_kernel: dict[str, list[float]] = defaultdict(list)
    for name, us in device_kernels(events, processes, threads):
        per_kernel[name].append(us)
    total_steps = steps * calls
    return {
        "wall_us": wall * 1e6 / total_steps,
        "kernels": per_kernel,
        "steps": total_steps,
        "parts": instruction_parts(hlo),
        "threads": thread_summary(events, processes, threads),
        "sample_events": [e for e in events if e["pid"] in device_pids(processes)][:300],
    }


def print_profile(result: dict[str, Any], top: int) -> None:
    steps, parts = result["steps"], result["parts"]
    rows = sorted(
        ((name, len(t) / steps, sum(t) / steps) for name, t in result["kernels"].items()),
        key=lambda row: -row[2],
    )
    busy = sum(row[2] for row in rows)
    launches = sum(row[1] for row in rows)
    wall = result["wall_us"]
    print("| trace process | thread | events | µs |\n|---|---|---:|---:|")
    for process, thread, n, us in result["threads"][:12]:
        print(f"| {process} | {thread} | {n} | {us:,.0f} |")
    print(
        f"\nper train step: wall {wall:.1f} µs (traced), device busy {busy:.1f} µs "
        f"({launches:.1f} launches), idle {wall - busy:.1f} µs\n"
    )
    by_part: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for name, n, us in rows:
        part = parts.get(name, "not in the HLO")
        by_part[part][0] += n
        by_part[part][1] += us
    print("| part | launches per step | device µs per step |")
    print("|---|---:|---:|")
    for part, (n, us) in sorted(by_part.items(), key=lambda kv: -kv[1][1]):
        print(f"| {part} | {n:.1f} | {us:.1f} |")
    print("\n| kernel | part | launches per step | device µs per step | µs per launch |")
    print("|---|---|---:|---:|---:|")
    for name, n, us in rows[:top]:
        print(
            f"| {name} | {parts.get(name, 'not in the HLO')} | {n:.2f} | {us:.2f} | {us / n:.2f} |"
        )
    if len(rows) > top:
        rest = rows[top:]
        print(
            f"| ({len(rest)} more) | | {sum(r[1] for r in rest):.2f} | "
            f"{sum(r[2] for r in rest):.2f} | |"
        )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="1", help="comma list of run counts R")
    p.add_argument("--steps", type=int, default=500, help="train steps per call (a block)")
    p.add_argument("--calls", type=int, default=4, help="traced calls")
    p.add_argument("--replay-kernels", choices=("jax", "pallas"), default="jax")
    p.add_argument("--top", type=int, default=100, help="kernels listed, costliest first")
    p.add_argument("--json", default=None, help="also write each width's kernel times here")
    p.add_argument("--hlo-dir", default=None, help="write each width's optimized HLO here")
    roofline.add_dqn_path_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    roofline.use_dqn_paths(*roofline.dqn_paths_of(args))
    print("# Device time of each kernel of the CartPole train step\n")
    for line in benchtools.machine_lines():
        print(line)
    print(f"- {roofline.describe_dqn_paths(args)}")
    results = {}
    for runs in [int(x) for x in args.runs.split(",") if x.strip()]:
        print(f"\n## R = {runs}, replay kernels {args.replay_kernels}")
        results[runs] = profile(runs, args.steps, args.calls, args.replay_kernels, args.hlo_dir)
        print_profile(results[runs], args.top)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({str(r): v for r, v in results.items()}, f)


if __name__ == "__main__":
    main()
