"""Roofline of the CartPole DQN train step: FLOPs, bytes and kernels per step, and the bound.

What is measured
----------------
The program is the one `fper_jax.loop.make_sweep` compiles for the throughput benchmark's
CartPole setting (Dueling DQN (512, 128), RMSprop, B 32, N 1e4, ``fper_lp`` mu .9, learning
from step 1, a null evaluation env), at run widths R in ``--widths`` with ``run_width=0`` (one
``vmap`` of all R runs: the GPU default). For each R:

* ``step``: the body of the loop's inner ``lax.scan`` (one train step of all R runs: act, env,
  add, sample, learn, priority update), taken from the sweep's jaxpr and compiled on its own
  with its carry donated, so it updates the replay buffer in place as the loop does. XLA's cost
  analysis counts a loop body once, not per iteration, which is why the body is compiled
  alone; for a ``conditional`` it counts the costlier branch, so the learn-or-skip branch is
  counted as learning and DQN's target copy (`agents.base.copy_when_due`) as if it were due at
  every step: ``--target-copy`` and the hand model give the amortized figure.
* ``learn`` / ``replay`` / ``act+env``: the step's parts alone (as in
  ``train_throughput.py --profile``), one call of each, vmapped over R.
* kernels per step: the instructions of the inner scan's ``while`` body in the *whole* sweep
  program's optimized HLO that launch work (fusions, custom calls such as cuBLAS GEMMs, and
  unfused ops; parameters, tuples, get-tuple-element, bitcasts and constants are free),
  counted through nested conditionals (every branch, though one runs) and loops but not
  inside fusions. On the CPU these are
  XLA:CPU's fusions, not the GPU's kernels: run it on the GPU for those. By part: each
  kernel's innermost user source line (its stack frame in the HLO's metadata) names it
  replay (``fper_jax/replay*``), agent (act + learn: ``fper_jax/agents``, flax, optax), env
  or loop; copies that XLA inserts carry no frame (unattributed). ``--attribute-hlo`` counts
  them in HLO files written earlier by ``--hlo-dir``, with no compile.
* by hand: parameter counts x 4 bytes x passes (the model below), the activations, and FLOPs
  2 x MACs of every matmul.

Bounds: bytes / HBM bandwidth (H100 SXM 3.35 TB/s, H200 4.8 TB/s) and FLOPs / FLOP rate
(dense: ~989 TFLOP/s bf16, ~495 TF32, ~67 fp32 non-tensor; H100 and H200 share the GH100 die
and its FLOP rates). Units: 1 TB/s = 1e12 B/s, 1 TFLOP/s = 1e12 FLOP/s.

Usage::

    python experiments/benchmarks/roofline.py                      # widths 1,64,1024
    python experiments/benchmarks/roofline.py --widths 1,64 --target-copy select
    python experiments/benchmarks/roofline.py --widths 1 --replay-kernels pallas --hlo-dir h
    python experiments/benchmarks/roofline.py --attribute-hlo h/sweep_R1.hlo.txt
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import optax
from jax.extend import core as jex_core

from fper_jax import (  # noqa: E402
    envs,
    execution,
    loop,  # noqa: E402
    replay,
)
from fper_jax.agents import base as agent_base  # noqa: E402
from fper_jax.agents import dense_rmsprop, dueling_dqn, fused_dqn, losses  # noqa: E402
from fper_jax.agents.base import Transition  # noqa: E402
from fper_jax.config import TracedConfig, TrainConfig  # noqa: E402
from fper_jax.hparams import HParams  # noqa: E402

BATCH = 32
CAPACITY = 10_000
HIDDEN = (512, 128)
OBS_DIM, NUM_ACTIONS = 4, 2
VARIANT, MU = "fper_lp", 0.90
BETA = 0.4  # PER's importance-sampling exponent in the replay benchmarks
TARGET_PERIOD = 500
F32 = 4  # bytes

GPUS = {  # bytes/s of HBM; FLOP/s dense
    "H100 SXM": {"hbm": 3.35e12},
    "H200": {"hbm": 4.8e12},
}
FLOP_RATES = {"bf16 tensor": 989e12, "tf32 tensor": 495e12, "fp32 non-tensor": 67e12}

# Instructions that launch no kernel of their own.
FREE_OPS = {
    "parameter",
    "get-tuple-element",
    "tuple",
    "constant",
    "bitcast",
    "after-all",
    "partition-id",
    "replica-id",
    "opt-barrier",
}


# Where a kernel's source line lies (its innermost user frame) -> the step's part.
PARTS = (
    ("fper_jax/replay", "replay"),
    ("fper_jax/agents/", "agent (act + learn)"),
    ("/flax/", "agent (act + learn)"),
    ("/optax/", "agent (act + learn)"),
    ("fper_jax/envs/", "env"),
    ("fper_jax/", "loop"),
)


# ----------------------------------------------------------------------------- the program


def cartpole_config(chunk: int, replay_kernels: str = "jax") -> TrainConfig:
    """train_throughput.py's CartPole setting at run width 0 (all runs in one vmap)."""
    return TrainConfig(
        replay_kernels=replay_kernels,
        env="cartpole",
        batch_size=BATCH,
        capacity=CAPACITY,
        hidden=HIDDEN,
        target_period=TARGET_PERIOD,
        eval_every=chunk,
        total_steps=chunk * 10_000,
        eval_episodes=1,
        learning_starts=1,
        run_width=0,
    )


def parse_kernel(spec: str) -> dense_rmsprop.Kernel:
    """`dense_rmsprop.Kernel` of ``RxC/wW`` (tile R x C, W warps) and optional parts:
    ``fresh`` (not in place), ``outer`` or ``xla`` (g's computation), ``lN`` (N row tiles per
    program) and ``sS`` (S pipelining stages), e.g. ``32x128/w4/outer/l4/s2``."""
    parts = spec.split("/")
    if (
        len(parts) < 2
        or not re.fullmatch(r"\d+x\d+", parts[0])
        or not re.fullmatch(r"w\d+", parts[1])
    ):
        raise ValueError(f"a fused kernel {spec!r}: RxC/wW[/fresh][/outer|/xla][/lN][/sS]")
    settings: dict[str, Any] = {
        "block": tuple(int(n) for n in parts[0].split("x")),
        "num_warps": int(parts[1][1:]),
    }
    for part in parts[2:]:
        if part == "fresh":
            key, value = "in_place", False
        elif part in ("outer", "xla"):
            key, value = "grad_by", part
        elif re.fullmatch(r"[ls]\d+", part):
            key, value = ("loop" if part[0] == "l" else "num_stages"), int(part[1:])
        else:
            key = value = None
        if key is None or key in settings:
            raise ValueError(
                f"a fused kernel part {part!r} in {spec!r}: each of fresh, outer or xla, lN, "
                "sS at most once"
            )
        settings[key] = value
    return dense_rmsprop.Kernel(**settings)


def parse_update_kernel(spec: str) -> fused_dqn.Kernel:
    """`fused_dqn.Kernel` of ``cN/wW`` (chunk N, W warps) and optional parts, in this order:
    ``sS`` (S pipelining stages), ``fresh`` (not in place), ``select`` (no branch for Double
    DQN's forward), ``splitP`` (three kernels, P forward programs a run), e.g. ``c64/w8/s2``
    or ``c32/w4/split4``."""
    pattern = r"c(\d+)/w(\d+)((?:/s\d+)?)((?:/fresh)?)((?:/select)?)((?:/split\d+)?)"
    match = re.fullmatch(pattern, spec)
    if match is None:
        raise ValueError(f"a fused update kernel {spec!r}: cN/wW[/sS][/fresh][/select][/splitP]")
    chunk, warps, stages, fresh, select, split = match.groups()
    return fused_dqn.Kernel(
        chunk=int(chunk),
        num_warps=int(warps),
        num_stages=int(stages[2:]) if stages else 1,
        in_place=not fresh,
        branch=not select,
        split=bool(split),
        forward_programs=int(split[6:]) if split else 1,
    )


def use_dqn_paths(
    target_copy: str = "branch",
    online_forward: str = "when-double",
    flat_optimizer: bool = False,
    td_gather: str = "index",
    joint_forward: str = "auto",
    fused_rmsprop: str = "auto",
    fused_tile: str = "64x64/w4",
    fused_update: str = "auto",
    act_ahead: str = "auto",
    replay_ahead: str = "auto",
    scan_unroll: int = 0,
    replay_warps: int = 0,
) -> None:
    """Which DQN code paths to compile, for before/after measurements (patched into the DQN
    module; the library's paths are the defaults).

    ``target_copy``: ``branch`` (`agents.base.copy_when_due`) or ``select``: the old select of
    both networks at every update. ``online_forward``: ``when-double``
    (`agents.base.computed_where_any`: the online net's forward on s_t only where some run is
    Double DQN) or ``always``: the old forward at every update. ``never`` (either): the
    program of a step on which the branch is not taken (no copy due, no Double DQN run), whose
    cost analysis is the cost of such a step; its results are wrong on the other steps.
    ``flat_optimizer``: the optimizer through ``optax.flatten`` (one update of all parameters
    as one vector) instead of one per parameter array. ``td_gather``: ``index`` (the
    library's ``q_tm1[a_tm1]`` in `losses.dqn_td_error`, whose gradient is a scatter) or
    ``where``: the same value as a masked sum over the actions (an elementwise gradient).
    ``joint_forward``: ``auto`` (the library's default: on a GPU, one online forward of s_{t-1}
    and s_t up to `dueling_dqn.JOINT_FORWARD_MAX_RUNS` runs), ``off`` or ``on`` (at any width);
    an ``online_forward`` other than ``when-double`` (a setting of the two forwards) turns it
    off. ``fused_rmsprop``: ``auto`` (the library's `dueling_dqn.FUSED_RMSPROP_ON_GPU`),
    ``off`` or ``on`` on a GPU (`agents.dense_rmsprop`'s step of the layers it takes; never on
    a CPU, where it is Pallas' interpreter), or ``on-dx``: ``on`` with the backward split at
    the fused layer (`dueling_dqn.FUSED_RMSPROP_INPUT_GRAD`); ``flat_optimizer`` turns it off
    (its state is not per leaf). ``fused_tile``: its `dense_rmsprop.Kernel`, `parse_kernel`'s
    ``RxC/wW[/...]``, and a last part ``/unordered``: the kernel not ordered after the
    backward (`dueling_dqn.FUSED_RMSPROP_AFTER_BACKWARD` False). ``fused_update``: ``auto``
    (the library's `dueling_dqn.FUSED_UPDATE_ON_GPU`), ``off``, or a `fused_dqn.Kernel` as
    `parse_update_kernel`'s ``cN/wW[/sS][/fresh][/select][/splitP]``: the whole update in
    that kernel (one or three a run) on a GPU (`agents.fused_dqn`) at every width (``auto``
    keeps the library's kernels, narrow and wide, and `dueling_dqn.FUSED_UPDATE_MIN_RUNS`),
    before ``fused_rmsprop``;
    ``flat_optimizer`` turns it off. ``act_ahead``: ``auto`` (the library's
    `dueling_dqn.ACT_AHEAD`), ``off`` or ``on``: where the update is fused, the next step's
    act from its torso kernel's sums (`agents.base.Lookahead`) instead of a forward.
    ``replay_ahead`` (a loop path): ``auto`` (the library's `loop.REPLAY_AHEAD`), ``off`` or
    ``on``: on the Pallas replay path, each step's priority update in the next step's replay
    kernel (`replay.update_add_and_sample`). ``scan_unroll``: training steps per trip of the
    loop's scan (`loop.SCAN_UNROLL`; 0: the library's, `loop.scan_unroll`). ``replay_warps``:
    Triton's warps per program of the replay kernels (`tree_walk.NUM_WARPS`; 0: the library's).
    """
    # The library's execution choices are settings now (`fper_jax.execution.Execution`, a
    # field of `TrainConfig`); this switchboard has not been ported to them, so it refuses
    # every value but the library's own instead of patching globals nothing reads.
    asked = {
        "joint_forward": joint_forward,
        "fused_rmsprop": fused_rmsprop,
        "fused_tile": fused_tile,
        "fused_update": fused_update,
        "act_ahead": act_ahead,
        "replay_ahead": replay_ahead,
        "scan_unroll": scan_unroll,
        "replay_warps": replay_warps,
    }
    library = {
        "joint_forward": "auto",
        "fused_rmsprop": "auto",
        "fused_tile": "64x64/w4",
        "fused_update": "auto",
        "act_ahead": "auto",
        "replay_ahead": "auto",
        "scan_unroll": 0,
        "replay_warps": 0,
    }
    moved = [f"{k}={v}" for k, v in asked.items() if v != library[k]]
    if moved or flat_optimizer:
        raise SystemExit(
            f"{', '.join(moved or ['flat_optimizer'])}: not ported to fper_jax.execution yet; "
            "set TrainConfig.execution (CLI keys update, act_ahead, ...) instead"
        )
    dueling_dqn.dqn_td_error = masked_dqn_td_error if td_gather == "where" else losses.dqn_td_error
    dueling_dqn.make_optimizer = (
        (lambda name, lr: optax.flatten(agent_base.make_optimizer(name, lr)))
        if flat_optimizer
        else agent_base.make_optimizer
    )
    if target_copy == "select":
        dueling_dqn.copy_when_due = lambda due, source, current, axis_name=None: (
            agent_base.select_tree(due, source, current)
        )
    elif target_copy == "never":
        dueling_dqn.copy_when_due = lambda due, source, current, axis_name=None: current
    else:
        dueling_dqn.copy_when_due = agent_base.copy_when_due
    if online_forward == "always":
        dueling_dqn.computed_where_any = lambda pred, compute, axis_name=None: compute()
    elif online_forward == "never":

        def zeros(pred, compute, axis_name=None):
            shapes = jax.eval_shape(compute)
            return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        dueling_dqn.computed_where_any = zeros
    else:
        dueling_dqn.computed_where_any = agent_base.computed_where_any


def dqn_paths_of(args: argparse.Namespace) -> tuple:
    """`use_dqn_paths`' arguments from `add_dqn_path_args`' parsed flags."""
    return (
        args.target_copy,
        args.online_forward,
        args.flat_optimizer,
        args.td_gather,
        args.joint_forward,
        args.fused_rmsprop,
        args.fused_tile,
        args.fused_update,
        args.act_ahead,
        args.replay_ahead,
        args.scan_unroll,
        args.replay_warps,
    )


def describe_dqn_paths(args: argparse.Namespace) -> str:
    """The DQN paths of `add_dqn_path_args`' parsed flags, for a benchmark's header."""
    return (
        f"DQN target copy {args.target_copy}, online forward on s_t {args.online_forward}, "
        f"flat optimizer {args.flat_optimizer}, TD gather {args.td_gather}, joint forward "
        f"{args.joint_forward}, fused RMSprop {args.fused_rmsprop} ({args.fused_tile}), fused "
        f"update {args.fused_update}, act ahead {args.act_ahead}, replay ahead "
        f"{args.replay_ahead}, scan unroll {args.scan_unroll or 'auto'}, replay warps "
        f"{args.replay_warps or execution.REPLAY_WARPS}"
    )


def masked_dqn_td_error(q_tm1, a_tm1, r_t, discount_t, q_t_target, q_t_online, double):
    """`losses.dqn_td_error` with Q(s_{t-1}, a_{t-1}) read as a masked sum over the actions
    (exact: one term), so its gradient is elementwise instead of a scatter."""
    selector = jnp.where(double, q_t_online, q_t_target)
    target = jax.lax.stop_gradient(r_t + discount_t * q_t_target[jnp.argmax(selector)])
    taken = jnp.arange(q_tm1.shape[-1]) == a_tm1
    return target - jnp.sum(jnp.where(taken, q_tm1, 0.0))


def add_dqn_path_args(parser: argparse.ArgumentParser) -> None:
    """``--target-copy``, ``--online-forward``, ``--flat-optimizer``, ``--td-gather``,
    ``--joint-forward``, ``--fused-rmsprop``, ``--fused-update``, ``--act-ahead``,
    ``--replay-ahead``, ``--scan-unroll`` and ``--replay-warps`` (see
    `use_dqn_paths`; `dqn_paths_of` reads them)."""
    parser.add_argument(
        "--target-copy",
        choices=("branch", "select"),
        default="branch",
        help="DQN target copy: the library's branch, or the old per-update select",
    )
    parser.add_argument(
        "--online-forward",
        choices=("when-double", "always"),
        default="when-double",
        help="DQN online forward on s_t: only where some run is Double DQN, or the old always",
    )
    parser.add_argument(
        "--flat-optimizer",
        action="store_true",
        help="DQN optimizer on one flat vector of all parameters (optax.flatten), not per leaf",
    )
    parser.add_argument(
        "--joint-forward",
        choices=("auto", "off", "on"),
        default="auto",
        help="DQN online forwards on s_{t-1} and s_t as one: the library's width rule, never, "
        "or at any width",
    )
    parser.add_argument(
        "--td-gather",
        choices=("index", "where"),
        default="index",
        help="DQN TD error's Q(s, a): the library's index (a scatter in the gradient) or a "
        "masked sum",
    )
    parser.add_argument(
        "--fused-rmsprop",
        choices=("auto", "off", "on", "on-dx"),
        default="auto",
        help="DQN RMSprop step of the torso layers it takes as one Pallas kernel with the weight "
        "gradient (agents.dense_rmsprop), on a GPU: the library's default, never, always, or "
        "always with the backward split at the layer (the kernel also gives dz W^T)",
    )
    parser.add_argument(
        "--fused-tile",
        default="64x64/w4",
        help="the fused RMSprop's tile of W and Triton warps per program, RxC/wW, with optional "
        "parts: /fresh (not in place), /outer or /xla (g's computation), /lN (N row tiles per "
        "program), /sS (S pipelining stages); last, /unordered: not ordered after the backward",
    )
    parser.add_argument(
        "--fused-update",
        default="auto",
        help="DQN whole update in Pallas kernels (agents.fused_dqn) on a GPU: auto "
        "(the library's default), off, or its kernel cN/wW[/sS][/fresh][/select][/splitP] "
        "(chunk N of the first layer, W warps, S pipelining stages, fresh: not in place, "
        "select: no branch, splitP: three kernels with P forward programs a run; without /sS "
        "one stage, where the library's kernels have three)",
    )
    parser.add_argument(
        "--act-ahead",
        choices=("auto", "off", "on"),
        default="auto",
        help="DQN act from the fused update's sums on the next observation (no forward): the "
        "library's default, never, or wherever the update is fused",
    )
    parser.add_argument(
        "--replay-ahead",
        choices=("auto", "off", "on"),
        default="auto",
        help="with --replay-kernels pallas, each step's priority update in the next step's "
        "replay kernel (replay.update_add_and_sample): the library's default, never, always",
    )
    parser.add_argument(
        "--scan-unroll",
        type=int,
        default=0,
        help="training steps per trip of the loop's scan (loop.SCAN_UNROLL; 0: the library's: "
        "loop.scan_unroll)",
    )
    parser.add_argument(
        "--replay-warps",
        type=int,
        default=0,
        help="Triton's warps per replay kernel program (tree_walk.NUM_WARPS; 0: the library's)",
    )


def sweep_program(runs: int, chunk: int, replay_kernels: str = "jax"):
    """(jitted sweep run, abstract states, abstract hps) of ``runs`` CartPole runs."""
    config = cartpole_config(chunk, replay_kernels)
    env = envs.make("cartpole")
    init, run = loop.make_sweep(config, env=env, eval_env=benchtools.null_env(env.spec))
    traced = TracedConfig()
    hp = HParams.create(traced, VARIANT, MU)
    hps = jax.tree.map(lambda x: jnp.broadcast_to(x, (runs, *x.shape)), hp)
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    states = jax.eval_shape(init, keys, hps)
    return run, states, hps


def find_scan_bodies(jaxpr: Any, length: int) -> list[jex_core.ClosedJaxpr]:
    """Bodies of every ``scan`` of ``length`` iterations in ``jaxpr``, outermost first."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            found.append(eqn.params["jaxpr"])
        for sub in jex_core.jaxprs_in_params(eqn.params):
            found.extend(find_scan_bodies(sub, length))
    return found


def step_body(run: Callable, states: Any, hps: Any, chunk: int) -> tuple[Callable, list]:
    """The inner scan's body (one train step of all runs) as a function, and its inputs'
    abstract values. The run is traced for 2 blocks, so only the inner scan has ``chunk``
    iterations (chunk must not be 2)."""
    # the jitted run's own trace: `make_jaxpr` would nest it, and jax refuses a nested jit's
    # compiler options (`sharding.compiler_options`)
    closed = run.trace(states, hps, 2 * chunk).jaxpr
    bodies = find_scan_bodies(closed.jaxpr, chunk)
    if len(bodies) != 1:
        raise RuntimeError(f"expected one scan of length {chunk}, found {len(bodies)}")
    body = bodies[0]
    avals = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype) for v in body.jaxpr.invars]
    return jex_core.jaxpr_as_fun(body), avals


# ----------------------------------------------------------------------------- HLO analysis


def cost(compiled: Any) -> dict[str, float]:
    """FLOPs and bytes accessed from XLA's cost analysis (a dict, or a list of one, by version)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list | tuple):
        analysis = analysis[0]
    return {
        "flops": float(analysis.get("flops", 0.0)),
        "bytes": float(analysis.get("bytes accessed", 0.0)),
        "transcendentals": float(analysis.get("transcendentals", 0.0)),
    }


_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*(.+?)\s+([\w\-]+)\((.*)$")


def split_computations(hlo: str) -> dict[str, list[str]]:
    """HLO module text -> {computation name: its instruction lines}."""
    computations: dict[str, list[str]] = {}
    current = None
    for line in hlo.splitlines():
        if current is None:
            match = _COMPUTATION.match(line)
            if match and "=" not in line.split("{")[0].split("(")[0]:
                current = match.group(1)
                computations[current] = []
        elif line.strip() == "}":
            current = None
        else:
            computations[current].append(line)
    return computations


def parse_instruction(line: str) -> tuple[str, str] | None:
    """(opcode, rest of the line) of one HLO instruction line, or None."""
    match = _INSTRUCTION.match(line)
    if not match:
        return None
    return match.group(2), match.group(3)


def instruction_name(line: str) -> str:
    """The name an HLO instruction line defines (``%fusion.3 = ...`` -> ``fusion.3``)."""
    return line.split("=", 1)[0].strip().removeprefix("ROOT ").lstrip("%")


def fused_root(computations: dict[str, list[str]], rest: str) -> str | None:
    """The ROOT line of the computation a fusion instruction (``rest`` of its line) calls."""
    fused = called(rest, "calls")
    roots = [x for x in computations.get(fused[0], []) if "ROOT" in x] if fused else []
    return roots[0] if roots else None


def called(rest: str, *attributes: str) -> list[str]:
    """The computations an instruction calls through ``attributes`` (body=, to_apply=, ...)."""
    names = []
    for attribute in attributes:
        for match in re.finditer(rf"\b{attribute}=(?:\{{([^}}]*)\}}|%?([\w.\-]+))", rest):
            listed = match.group(1) if match.group(1) is not None else match.group(2)
            names += [n.strip().lstrip("%") for n in listed.split(",") if n.strip()]
    return names


def train_step_while_body(computations: dict[str, list[str]], chunk: int) -> str:
    """The body of the ``while`` with a known trip count of ``chunk`` (the inner scan)."""
    bodies = []
    for lines in computations.values():
        for line in lines:
            parsed = parse_instruction(line)
            if parsed and parsed[0] == "while" and f'"n":"{chunk}"' in line:
                bodies += called(parsed[1], "body")
    if len(bodies) != 1:
        raise RuntimeError(f"expected one while loop of {chunk} iterations, found {bodies}")
    return bodies[0]


CONTROL_FLOW = ("conditional", "while", "call")
SUB_COMPUTATIONS = (
    "branch_computations",
    "true_computation",
    "false_computation",
    "body",
    "condition",
    "to_apply",
)


def launches(computations: dict[str, list[str]], name: str) -> Iterator[tuple[str, str, str]]:
    """(opcode, rest of the line, line) of every instruction of computation ``name`` that
    launches work, and of the conditionals, loops and calls inside it (not inside fusions),
    each control-flow instruction before those of the computations it calls."""
    for line in computations.get(name, []):
        parsed = parse_instruction(line)
        if parsed is None or parsed[0] in FREE_OPS:
            continue
        opcode, rest = parsed
        yield opcode, rest, line
        if opcode in CONTROL_FLOW:
            for sub in called(rest, *SUB_COMPUTATIONS):
                yield from launches(computations, sub)


def count_kernels(computations: dict[str, list[str]], name: str) -> Counter:
    """Kernel-launching instructions of computation ``name`` (`launches`), by kind:
    ``fusion``, ``custom-call`` (e.g. GEMMs), the opcode of other unfused ops, and
    ``conditional`` / ``while`` themselves."""
    return Counter(opcode for opcode, _, _ in launches(computations, name))


_FRAME = re.compile(r"stack_frame_id=(\d+)")


def source_files(hlo: str) -> dict[int, str]:
    """{stack frame id: the file of that frame} from the module's ``FileNames``,
    ``FileLocations`` and ``StackFrames`` tables (a frame's own location is its innermost,
    user-code line: JAX leaves its internal frames out)."""
    tables: dict[str, dict[int, str]] = {}
    section = None
    for line in hlo.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section, tables[line] = line, {}
        elif section and line.strip() and line.split(" ", 1)[0].isdigit():
            number, rest = line.split(" ", 1)
            tables[section][int(number)] = rest
        else:
            section = None
    files = {i: name.strip('"') for i, name in tables.get("FileNames", {}).items()}
    location_file = {
        i: int(re.search(r"file_name_id=(\d+)", rest).group(1))
        for i, rest in tables.get("FileLocations", {}).items()
    }
    return {
        i: files[location_file[int(re.search(r"file_location_id=(\d+)", rest).group(1))]]
        for i, rest in tables.get("StackFrames", {}).items()
    }


def part_of(path: str | None) -> str:
    """The step part (`PARTS`) of a source file; ``unattributed`` for none."""
    if path is None:
        return "unattributed"
    return next((part for key, part in PARTS if key in path), "other")


def kernels_by_part(
    computations: dict[str, list[str]], name: str, frames: dict[int, str]
) -> Counter:
    """The kernels `count_kernels` counts in ``name``, by the step part of their source line (a
    fusion's own metadata, else its fused computation's root's); conditionals and loops are
    counted through, not themselves."""
    counts: Counter = Counter()
    for opcode, rest, line in launches(computations, name):
        if opcode in CONTROL_FLOW:
            continue
        frame = _FRAME.search(line)
        if frame is None and opcode == "fusion":
            root = fused_root(computations, rest)
            frame = _FRAME.search(root) if root else None
        counts[part_of(frames.get(int(frame.group(1))) if frame else None)] += 1
    return counts


# ----------------------------------------------------------------------------- parts alone


def example_item() -> Transition:
    """One CartPole transition's shapes and dtypes (a buffer's ``example_item``)."""
    return Transition(
        jnp.zeros(OBS_DIM),
        jnp.zeros((), jnp.int32),
        jnp.zeros(()),
        jnp.zeros((), bool),
        jnp.zeros(OBS_DIM),
    )


def replay_item(t: jax.Array) -> Transition:
    """The replay benchmarks' transition of step ``t`` ([] int32): a smooth observation, the
    action t % 2, reward 1, an episode end every 200 steps."""
    obs = jnp.sin(0.01 * t.astype(jnp.float32) + jnp.arange(4.0))
    return Transition(obs, t % 2, jnp.ones(()), t % 200 == 199, obs + 0.01)


def replay_td(sample) -> jax.Array:
    """The replay benchmarks' [B] TD errors of a `replay.Sample` (learning's stand-in: they
    depend on the sampled items and weights)."""
    return sample.items.reward - 0.5 * sample.items.obs.sum(-1) * sample.weights


def part_programs(
    runs: int, parts: tuple[str, ...], replay_kernels: str = "jax"
) -> dict[str, tuple[Callable, tuple]]:
    """One call of each of ``parts`` (learn, replay add+sample+update, act+env), vmapped over
    ``runs``: {name: (jitted function, abstract arguments)}."""
    config = cartpole_config(500)
    env = envs.make("cartpole")
    axis = "run_batch"
    agent = loop.make_agent(config, env.spec, axis)
    hp = HParams.create(TracedConfig(), VARIANT, MU)
    key = jax.random.PRNGKey(0)
    agent_state = jax.eval_shape(agent.init, key, jnp.zeros(OBS_DIM), hp.agent)
    buffer = jax.eval_shape(lambda: replay.init(CAPACITY, example_item(), kernels=replay_kernels))
    env_state, obs = jax.eval_shape(env.reset, key)
    batch = Transition(
        jnp.zeros((BATCH, OBS_DIM)),
        jnp.zeros(BATCH, jnp.int32),
        jnp.zeros(BATCH),
        jnp.zeros(BATCH, bool),
        jnp.zeros((BATCH, OBS_DIM)),
    )

    def learn(state, batch, weights, hp):
        return agent.learn(state, batch, weights, hp)[:2]

    def replay_step(buffer, key, t, hp):
        buffer, sample = replay.add_and_sample(buffer, replay_item(t), key, BATCH, hp, BETA)
        return replay.update(buffer, sample.indices, replay_td(sample), hp, apply=True)

    def act_env(agent_state, env_state, obs, key, t, hp):
        k_act, k_step = jax.random.split(key)
        action = agent.act(agent_state, obs, k_act, t, hp, explore=True)
        return env.step(env_state, action, k_step)

    def stack(tree):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct((runs, *x.shape), x.dtype), tree)

    keys = stack(jax.eval_shape(lambda: key))
    t = jax.ShapeDtypeStruct((runs,), jnp.int32)
    programs = {
        "learn": (
            jax.jit(jax.vmap(learn, axis_name=axis), donate_argnums=0),
            (stack(agent_state), stack(batch), stack(jnp.ones(BATCH)), stack(hp.agent)),
        ),
        "replay": (
            jax.jit(jax.vmap(replay_step), donate_argnums=0),
            (stack(buffer), keys, t, stack(hp.replay)),
        ),
        "act+env": (
            jax.jit(jax.vmap(act_env), donate_argnums=1),
            (stack(agent_state), stack(env_state), stack(obs), keys, t, stack(hp.agent)),
        ),
    }
    return {name: programs[name] for name in parts}


# ----------------------------------------------------------------------------- by hand


def dense_shapes() -> list[tuple[int, int]]:
    """(fan_in, fan_out) of every dense layer of the Dueling network: torso, value, advantage."""
    widths = (OBS_DIM, *HIDDEN)
    torso = list(zip(widths[:-1], widths[1:], strict=True))
    return [*torso, (HIDDEN[-1], 1), (HIDDEN[-1], NUM_ACTIONS)]


def by_hand(target_copy: str, online_forward: str) -> dict[str, float]:
    """Bytes and FLOPs of one learner update of one run, from the parameter count.

    Parameter passes (P = 4 bytes x parameters): forward of the online net on s_{t-1} (1 read)
    and, unless skipped (no Double DQN run), on s_t (1), target net on s_t (1), backward (1
    read of the weights for the input gradients, 1 write of the gradients), RMSprop (read g,
    ν, θ; write ν, θ: 5), and the target copy: a select at every update (read both nets, write
    one: 3) or a branch due every ``TARGET_PERIOD`` updates (3 / period). Activations: every
    layer's output of B samples is written once and read once per forward (2 or 3) and again in
    the backward (counted as two forwards). FLOPs: 2 x MACs per sample per forward; the
    backward is 2x a forward.
    """
    n_params = sum(i * o + o for i, o in dense_shapes())
    macs = sum(i * o for i, o in dense_shapes())
    activations = sum(o for _, o in dense_shapes())
    copy_passes = 3.0 if target_copy == "select" else 3.0 / TARGET_PERIOD
    forwards = 3.0 if online_forward == "always" else 2.0
    passes = {"forwards": forwards, "backward": 2.0, "optimizer": 5.0, "target copy": copy_passes}
    param_bytes = n_params * F32
    activation_bytes = BATCH * activations * F32 * 2 * (forwards + 2)
    flops = BATCH * 2 * macs * (forwards + 2)
    return {
        "params": n_params,
        "param_bytes": param_bytes,
        **{f"bytes {k}": v * param_bytes for k, v in passes.items()},
        "bytes activations": activation_bytes,
        "bytes": sum(passes.values()) * param_bytes + activation_bytes,
        "flops": flops,
    }


# ----------------------------------------------------------------------------- report


def bounds_us(bytes_per_step: float, flops_per_step: float) -> dict[str, float]:
    """Lower bounds in µs on one step: bytes / bandwidth per GPU, FLOPs / rate per precision."""
    out = {f"mem {gpu}": bytes_per_step / v["hbm"] * 1e6 for gpu, v in GPUS.items()}
    out.update({f"flop {k}": flops_per_step / rate * 1e6 for k, rate in FLOP_RATES.items()})
    return out


SETTINGS = {  # label: (target copy, online forward on s_t)
    "old: select every update, online forward always": ("select", "always"),
    "new, as compiled (cost analysis counts each cond's costlier branch)": (
        "branch",
        "when-double",
    ),
    "new, a step as run (no copy due, no Double DQN run)": ("never", "never"),
}


def analyse_width(
    runs: int,
    chunk: int,
    paths: tuple,
    hlo_dir: str | None = None,
    replay_kernels: str = "jax",
) -> dict[str, Any]:
    """Cost analysis of the step and of learn under every `SETTINGS` entry; the kernel count
    of the whole sweep program and the other parts under ``paths``."""
    started = time.perf_counter()
    out: dict[str, Any] = {"runs": runs, "step": {}, "learn": {}}
    for label, setting in SETTINGS.items():
        use_dqn_paths(*setting, *paths[2:])
        run, states, hps = sweep_program(runs, chunk, replay_kernels)
        body, avals = step_body(run, states, hps, chunk)
        step = jax.jit(body, donate_argnums=tuple(range(len(avals)))).lower(*avals).compile()
        out["step"][label] = cost(step)
        fn, args = part_programs(runs, parts=("learn",))["learn"]
        out["learn"][label] = cost(fn.lower(*args).compile())
    use_dqn_paths(*paths)
    run, states, hps = sweep_program(runs, chunk, replay_kernels)
    full = run.lower(states, hps, chunk).compile()
    hlo = full.as_text()
    if hlo_dir:
        os.makedirs(hlo_dir, exist_ok=True)
        with open(os.path.join(hlo_dir, f"sweep_R{runs}.hlo.txt"), "w") as f:
            f.write(hlo)
    out.update(kernel_counts(hlo, chunk, f"R={runs}"))
    out["parts"] = {}
    parts = part_programs(runs, ("replay", "act+env"), replay_kernels)
    for name, (fn, args) in parts.items():
        out["parts"][name] = cost(fn.lower(*args).compile())
    out["compile_s"] = time.perf_counter() - started
    return out


def kernel_counts(hlo: str, chunk: int, source: str) -> dict[str, Any]:
    """Kernels of one train step (the inner scan's body, a ``while`` of ``chunk`` iterations)
    of a sweep's optimized HLO: by kind, their total, and by the step part of their source
    line. ``source`` names the HLO in a failure's message."""
    computations = split_computations(hlo)
    try:
        body = train_step_while_body(computations, chunk)
    except RuntimeError as error:  # an HLO printed unlike XLA 0.10's: keep the cost analysis
        print(f"kernel count failed for {source}: {error}", flush=True)
        return {"kernels": {}, "kernels_total": 0, "kernels_by_part": {}}
    kernels = count_kernels(computations, body)
    by_part = kernels_by_part(computations, body, source_files(hlo))
    return {
        "kernels": dict(kernels.most_common()),
        "kernels_total": sum(kernels.values()),
        "kernels_by_part": dict(by_part.most_common()),
    }


_ARRAY = re.compile(r"\b(pred|[suf]\d+|bf16)\[([\d,]*)\]")


def result_bytes(shape: str) -> int:
    """Bytes of an HLO result shape (a tuple's arrays summed): ``f32[8,4]{1,0}`` -> 128."""
    total = 0
    for dtype, dims in _ARRAY.findall(shape):
        size = 1 if dtype == "pred" else max(int(dtype.lstrip("bsuf") or 16) // 8, 1)
        for dim in filter(None, dims.split(",")):
            size *= int(dim)
        total += size
    return total


def large_kernels(hlo: str, chunk: int, min_bytes: int) -> list[tuple[str, str, str, int]]:
    """The train step's kernels (`launches` of the inner scan's body) whose results hold at
    least ``min_bytes``: (instruction name, what it does, result shape, bytes), largest first.
    What it does: the opcode, a fusion's root opcode (``fusion:copy``, ``fusion:transpose``:
    layout changes XLA inserted), a custom call's target."""
    computations = split_computations(hlo)
    rows = []
    for opcode, rest, line in launches(computations, train_step_while_body(computations, chunk)):
        if opcode in CONTROL_FLOW:
            continue
        shape = _INSTRUCTION.match(line).group(1)
        size = result_bytes(shape)
        if size < min_bytes:
            continue
        kind = opcode
        if opcode == "fusion":
            root = fused_root(computations, rest)
            root = parse_instruction(root) if root else None
            kind = f"fusion:{root[0]}" if root else opcode
        elif opcode == "custom-call":
            target = re.search(r'custom_call_target="([^"]+)"', rest)
            kind = f"custom-call:{target.group(1)}" if target else opcode
        rows.append((instruction_name(line), kind, shape.split("{")[0], size))
    return sorted(rows, key=lambda row: -row[3])


def kernel_lines(result: dict[str, Any]) -> list[str]:
    kernels = ", ".join(f"{k} {v}" for k, v in result["kernels"].items())
    parts = ", ".join(f"{k} {v}" for k, v in result["kernels_by_part"].items())
    return [
        f"kernels per step (inner scan body): {result['kernels_total']} ({kernels})",
        f"kernels per step by part (conditionals counted through, every branch): {parts}",
    ]


def print_width(result: dict[str, Any], hand: dict[str, dict[str, float]]) -> None:
    runs = result["runs"]
    print(f"\n## R = {runs:,} runs (run width 0), {result['compile_s']:.0f} s to compile\n")
    print("| program | GFLOP per step | MB per step | per run: MFLOP | per run: MB |")
    print("|---|---:|---:|---:|---:|")
    rows = [(f"train step, {k}", c) for k, c in result["step"].items()]
    rows += [(f"learn, {k}", c) for k, c in result["learn"].items()]
    rows += list(result["parts"].items())
    rows += [(f"by hand: learn, {k}", c) for k, c in hand.items()]
    for name, c in rows:
        print(
            f"| {name} | {c['flops'] * (runs if 'by hand' in name else 1) / 1e9:,.3f} | "
            f"{c['bytes'] * (runs if 'by hand' in name else 1) / 1e6:,.2f} | "
            f"{c['flops'] / (1 if 'by hand' in name else runs) / 1e6:,.2f} | "
            f"{c['bytes'] / (1 if 'by hand' in name else runs) / 1e6:,.3f} |"
        )
    print("\nBounds on one step from the step's cost analysis (µs per step; aggregate steps/s):\n")
    names = list(bounds_us(1.0, 1.0))
    print("| train step | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for label, c in result["step"].items():
        cells = [
            f"{us:,.1f} µs, {runs / us * 1e6:,.0f}/s"
            for us in bounds_us(c["bytes"], c["flops"]).values()
        ]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("\n" + "\n".join(kernel_lines(result)))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--widths", default="1,64,1024", help="comma list of run counts R")
    p.add_argument("--chunk", type=int, default=500, help="train steps per block (eval_every)")
    add_dqn_path_args(p)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--hlo-dir", default=None, help="write each width's optimized HLO here")
    p.add_argument(
        "--replay-kernels",
        choices=("jax", "pallas"),
        default="jax",
        help="the replay tree's kernels (TrainConfig.replay_kernels); Pallas kernels carry no "
        "cost analysis, so their bytes and FLOPs are missing from the rows",
    )
    p.add_argument(
        "--attribute-hlo",
        default=None,
        help="comma list of HLO files written by --hlo-dir: only count their kernels by part "
        "(with the --chunk they were written with)",
    )
    p.add_argument(
        "--large-mb",
        type=float,
        default=None,
        help="with --attribute-hlo: also list the step's kernels whose results hold at least "
        "this many MB (copies and transposes XLA inserted show as fusion:copy / transpose)",
    )
    args = p.parse_args(argv)
    if args.chunk == 2:
        raise SystemExit("--chunk must not be 2 (the outer scan of the traced run has 2 blocks)")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.attribute_hlo:
        for path in args.attribute_hlo.split(","):
            with open(path) as f:
                hlo = f.read()
            print(f"{path}:\n  " + "\n  ".join(kernel_lines(kernel_counts(hlo, args.chunk, path))))
            if args.large_mb is not None:
                print("\n| kernel | what | result | MB |\n|---|---|---|---:|")
                for name, kind, shape, size in large_kernels(hlo, args.chunk, args.large_mb * 1e6):
                    print(f"| `{name}` | {kind} | {shape} | {size / 1e6:,.1f} |")
        return
    use_dqn_paths(*dqn_paths_of(args))
    print("# Roofline of the CartPole DQN train step\n")
    for line in benchtools.machine_lines():
        print(line)
    print(
        f"- cost analysis and HLO of backend {jax.default_backend()!r} (on a CPU these are "
        f"XLA:CPU's, not a GPU's); {describe_dqn_paths(args)}; replay kernels "
        f"{args.replay_kernels}"
    )
    hand_by_setting = {
        "old": by_hand("select", "always"),
        "new (copy amortized over the period)": by_hand("branch", "when-double"),
    }
    hand = by_hand(args.target_copy, args.online_forward)
    print(
        f"\nBy hand, one update of one run: {hand['params']:,} parameters "
        f"({hand['param_bytes'] / 1e3:,.1f} kB fp32); "
        + ", ".join(f"{k[6:]} {v / 1e6:.3f} MB" for k, v in hand.items() if k.startswith("bytes "))
        + f"; total {hand['bytes'] / 1e6:.3f} MB and {hand['flops'] / 1e6:.2f} MFLOP."
    )
    results = []
    for runs in [int(x) for x in args.widths.split(",") if x.strip()]:
        result = analyse_width(
            runs,
            args.chunk,
            dqn_paths_of(args),
            args.hlo_dir,
            args.replay_kernels,
        )
        results.append(result)
        print_width(result, hand_by_setting)
        if args.json:
            payload = {
                "backend": jax.default_backend(),
                "devices": [str(d) for d in jax.devices()],
                "target_copy": args.target_copy,
                "online_forward": args.online_forward,
                "fused_rmsprop": args.fused_rmsprop,
                "replay_kernels": args.replay_kernels,
                "by_hand_per_run_update": hand_by_setting,
                "widths": results,
            }
            with open(args.json, "w") as f:
                json.dump(payload, f, indent=1)


if __name__ == "__main__":
    main()
