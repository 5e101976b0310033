"""One CartPole run's replay step, the kernels' settings varied in one process (issue 22).

What is measured
----------------
The step is the profile's replay rows (`train_throughput.py --profile`): a key split, a
transition, the buffer's add and sample of B = 32 (the paper's DQN), a TD error from the
sample, and the update at those slots, in a `lax.scan` of ``--steps`` steps, vmapped over
``--runs`` runs (a sweep's width; 1 by default). Two forms:

* ``separate``: `replay.add_and_sample`, then `replay.update` (two kernels on the Pallas path);
* ``ahead``: `replay.update_add_and_sample`, each step's update run with the next step's add
  and sample (one kernel).

Each variant sets, on the Pallas path (``--replay-kernels``, default pallas):

* the tree's branching K (``--branching``; depth = ceil(log_K N), the dependent memory reads of
  a walk or a write);
* Triton's warps per program of the replay kernels (``--warps``; `tree_walk.NUM_WARPS`, set
  for a variant and restored after);
* the scan's unroll (``--unroll``: steps per trip of the compiled loop, whose per-trip cost the
  steps then share).

Reported per variant: µs per step (best of ``--repeats`` timings of back-to-back calls, as
`benchtools.time_calls`) and, with ``--trace``, the device time per step (the sum of the
kernels' durations in a profiler trace of ``--trace-calls`` calls) and the replay kernels' own
share of it.

Usage::

    python experiments/benchmarks/replay_step.py --branching 16,32,64,128 --warps 1,2,4,8 \
        --unroll 1,4 --trace
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import tempfile
import time
from collections import defaultdict

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import kernel_times  # the trace readers
import roofline  # the replay benchmarks' setting: B, N, the variant, the transitions
from roofline import BATCH, BETA, CAPACITY, example_item, replay_item, replay_td

from fper_jax import presets, replay
from fper_jax.hparams import make_run_hparams
from fper_jax.replay_kernels import tree_walk

FORMS = ("separate", "ahead")


def replay_hparams():
    """The traced replay settings of the CartPole FPER + lifetime pointer run (the preset's)."""
    return make_run_hparams(presets.CARTPOLE.traced, roofline.VARIANT, roofline.MU).replay


def scan_steps(form: str, steps: int, replay_hp, unroll: int = 1):
    """carry -> carry: ``steps`` replay steps of ``form`` ('separate' or 'ahead') in one scan
    (``unroll`` steps per loop trip). The carry is `initial_carry`'s."""
    if form not in FORMS:
        raise ValueError(f"form={form!r}; expected one of {', '.join(FORMS)}")

    def separate(c, _):
        buffer, key, t = c
        key, k_sample = jax.random.split(key)
        buffer, sample = replay.add_and_sample(
            buffer, replay_item(t), k_sample, BATCH, replay_hp, BETA
        )
        buffer = replay.update(buffer, sample.indices, replay_td(sample), replay_hp, apply=True)
        return (buffer, key, t + 1), None

    def ahead(c, _):
        buffer, key, t, pending = c
        key, k_sample = jax.random.split(key)
        buffer, sample = replay.update_add_and_sample(
            buffer, *pending, replay_item(t), k_sample, BATCH, replay_hp, BETA, apply=t > 0
        )
        return (buffer, key, t + 1, (sample.indices, replay_td(sample))), None

    body = separate if form == "separate" else ahead

    def run(carry):
        return jax.lax.scan(body, carry, None, length=steps, unroll=unroll)[0]

    return run


def initial_carry(form: str, buffer, key):
    """The scan's carry for ``form`` at step 0."""
    if form == "separate":
        return (buffer, key, jnp.zeros((), jnp.int32))
    pending = (jnp.zeros(BATCH, jnp.int32), jnp.zeros(BATCH))
    return (buffer, key, jnp.zeros((), jnp.int32), pending)


@contextlib.contextmanager
def triton_warps(num_warps: int):
    """The replay kernels compiled with ``num_warps`` warps per program
    (`tree_walk.NUM_WARPS`) within the block; jax's caches cleared on entry and exit, so each
    trace reads the setting."""
    saved = tree_walk.NUM_WARPS
    jax.clear_caches()
    tree_walk.NUM_WARPS = num_warps
    try:
        yield
    finally:
        tree_walk.NUM_WARPS = saved
        jax.clear_caches()


def device_us(run, carry, calls: int) -> tuple[float, dict[str, float]]:
    """(device µs per call, {kernel: device µs per call}) of ``calls`` traced calls."""
    carry = benchtools.block(run(carry))
    with tempfile.TemporaryDirectory() as log_dir:
        with jax.profiler.trace(log_dir, create_perfetto_trace=True):
            for _ in range(calls):
                carry = run(carry)
            benchtools.block(carry)
        events, processes, threads = kernel_times.trace_events(log_dir)
    per_kernel: dict[str, float] = defaultdict(float)
    for name, us in kernel_times.device_kernels(events, processes, threads):
        per_kernel[name] += us / calls
    return sum(per_kernel.values()), dict(per_kernel)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--forms", default="separate,ahead", help="separate, ahead")
    p.add_argument("--branching", default="32", help="tree branching factors K")
    p.add_argument(
        "--warps",
        default=str(tree_walk.NUM_WARPS),
        help="Triton warps per replay kernel program (default: the library's)",
    )
    p.add_argument("--unroll", default="1", help="scan steps per loop trip")
    p.add_argument("--runs", type=int, default=1, help="vmapped runs (the sweep's width)")
    p.add_argument("--replay-kernels", default="pallas", choices=("pallas", "jax"))
    p.add_argument("--steps", type=int, default=500, help="scanned steps per call")
    p.add_argument("--seconds", type=float, default=0.5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--trace", action="store_true", help="device time per step from a trace")
    p.add_argument("--trace-calls", type=int, default=4)
    return p.parse_args(argv)


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def main(argv=None) -> None:
    raise SystemExit(
        "not ported to fper_jax.execution yet: this benchmark rebound module globals the "
        "library no longer reads (pass TrainConfig.execution / replay.init(warps=) instead)"
    )
    args = parse_args(argv)
    print("# One run's replay step: the kernels' settings\n")
    for line in benchtools.machine_lines():
        print(line)
    replay_hp = replay_hparams()
    forms = [f for f in args.forms.split(",") if f]
    print(
        f"- N {CAPACITY:,}, B {BATCH}, {roofline.VARIANT} (mu {roofline.MU}), {args.runs} run(s), "
        f"replay kernels {args.replay_kernels}, {args.steps} steps per call\n"
    )
    header = "| K | depth | warps | unroll | form | µs per step | first call s |"
    if args.trace:
        header += " device µs per step | replay kernels' µs | idle µs |"
    rows = []
    settings = itertools.product(
        _ints(args.branching), _ints(args.warps), _ints(args.unroll), forms
    )
    for branching, warps, unroll, form in settings:
        buffer = replay.init(CAPACITY, example_item(), branching, args.replay_kernels)
        carry = initial_carry(form, buffer, jax.random.PRNGKey(0))
        carry = jax.tree.map(lambda x: jnp.stack([x] * args.runs), carry)
        depth = buffer.layout.depth
        with triton_warps(warps):
            run = jax.jit(jax.vmap(scan_steps(form, args.steps, replay_hp, unroll)))
            try:
                timing = benchtools.time_calls(run, carry, args.steps, args.seconds, args.repeats)
            except Exception as e:  # a setting Triton refuses: report it, go on
                print(f"K={branching} warps={warps} unroll={unroll} {form}: failed: {e!r}"[:400])
                continue
            us = timing.seconds_per_call / args.steps * 1e6
            row = f"| {branching} | {depth} | {warps} | {unroll} | {form} | {us:.1f} |"
            row += f" {timing.first_call_s:.1f} |"
            if args.trace:
                busy, kernels = device_us(run, carry, args.trace_calls)
                ours = sum(v for k, v in kernels.items() if k.endswith("_kernel"))
                row += (
                    f" {busy / args.steps:.1f} | {ours / args.steps:.1f} |"
                    f" {us - busy / args.steps:.1f} |"
                )
        print(row, flush=True)
        rows.append(row)
    print("\n" + header)
    print(_rule(header))
    for row in rows:
        print(row)


def _rule(header: str) -> str:
    cells = header.count("|") - 1
    return "|" + "|".join("---" if i == 4 else "---:" for i in range(cells)) + "|"


if __name__ == "__main__":
    start = time.perf_counter()
    main()
    print(f"\ntotal wall time: {time.perf_counter() - start:.0f} s")
