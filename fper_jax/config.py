"""Every setting of a training run, in one place, in plain Python (nothing here imports jax).

- `TrainConfig`: the static setting (env, agent, shapes, step counts); changing one recompiles.
- `TracedConfig`: the traced hyperparameters' values (learning rate, γ, α, β0, μ, ...); a sweep
  stacks one `fper_jax.hparams.HParams` per run from them, so they vary across runs of one
  compiled program.
- `VARIANTS`: the paper's replay settings as values of the buffer's traced flags.
- `RunSpec` / `sweep_specs`: the runs of a sweep (variant × μ × seeds).

Each field carries its help text (``metadata["help"]``); the command line's schema, ``--help``
and its OmegaConf structured config are generated from these dataclasses
(`fper_jax.cli_config`). Each dataclass checks itself when it is made and raises
``ValueError`` with one line naming the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from fper_jax.execution import Execution
from fper_jax.schema import help_of, setting  # noqa: F401 (help_of: the settings' help text)

AGENTS = ("dueling_dqn", "ddpg", "td3")
OPTIMIZERS = ("rmsprop", "adam")
REPLAY_KERNELS = ("jax", "pallas")  # as fper_jax.replay.sum_tree.KERNELS (tested)
MJX_ENVS = ("halfcheetah", "ant")  # the envs the mjx_* solver caps apply to
GYM_PREFIX = "gym:"  # env="gym:<gymnasium id>": any gymnasium env through the host bridge
ENV_ALIASES = {"lunarlander": "gym:LunarLander-v3"}

# Replay flags per variant: the paper's five settings and two of ours. mu is used by the
# "fresh" variants only; the others run with mu = 1 (`variant_mu`). pointer_rule (default
# "td", the paper's): what the lifetime pointer evicts by.
VARIANTS: dict[str, dict[str, bool | str]] = {
    "uniform": dict(prioritized=False, combined=False, lifetime_pointer=False, fresh=False),
    "per": dict(prioritized=True, combined=False, lifetime_pointer=False, fresh=False),
    "cer": dict(prioritized=True, combined=True, lifetime_pointer=False, fresh=False),
    "fper": dict(prioritized=True, combined=False, lifetime_pointer=False, fresh=True),
    "fper_lp": dict(prioritized=True, combined=False, lifetime_pointer=True, fresh=True),
    "per_lp": dict(prioritized=True, combined=False, lifetime_pointer=True, fresh=False),
    "fper_lpp": dict(
        prioritized=True, combined=False, lifetime_pointer=True, fresh=True, pointer_rule="priority"
    ),
}


INT32_MAX = 2**31 - 1  # step counters, slots and episode counts are int32 on the device
MAX_CAPACITY = 2**24  # the replay's sum tree indexes slots exactly in float32 (replay.MAX_CAPACITY)


def _check_int(name: str, value: Any, low: int, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(
            f"{name} must be an int >= {low}{' or None' if none_ok else ''}, got {value!r}"
        )
    if value > INT32_MAX:
        raise ValueError(f"{name}={value} is not allowed; expected at most 2**31 - 1 (int32)")


def check_number(
    name: str, value: float, upper: float | None = None, zero_ok: bool = False
) -> None:
    """``value`` finite, in (0, upper] ((0 or [0, upper] with ``zero_ok``); else ValueError."""
    low_ok = value >= 0 if zero_ok else value > 0
    if not (math.isfinite(value) and low_ok and (upper is None or value <= upper)):
        low = "[0" if zero_ok else "(0"
        allowed = f"{low}, {upper:g}]" if upper is not None else f"{low}, inf)"
        raise ValueError(f"{name}={value!r} is not allowed; expected a number in {allowed}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The static setting of a run: it shapes the compiled program. Defaults: CartPole, the
    paper's Section 5.1 where it says, ours (commented) where it does not."""

    env: str = setting(
        "cartpole", "preset (cartpole, lunarlander, halfcheetah, ant) or gym:<gymnasium id>"
    )
    agent: str = setting("dueling_dqn", "dueling_dqn, ddpg or td3")
    total_steps: int = setting(50_000, "env steps per run (a multiple of eval_every)")
    eval_every: int = setting(1_000, "env steps between evaluations")
    eval_episodes: int = setting(10, "greedy episodes per evaluation")
    batch_size: int = setting(32, "replay batch size (<= capacity)")
    capacity: int = setting(10_000, "replay buffer size")
    # Not in the paper: learning from step 1,000 rather than from a full buffer (Algorithm 1's
    # "t > N"), because with N = 1e4 and a 50k budget a full-buffer start leaves CartPole too
    # few updates.
    learning_starts: int = setting(1_000, "env steps before the first gradient update")
    hidden: tuple[int, ...] = setting(
        (512, 128), "layer widths, e.g. [512,128]", "an integer or a list of integers [a,b]"
    )
    # Not in the paper: a hard target copy every 500 updates, the common CartPole choice.
    target_period: int = setting(500, "learner updates between target copies (DQN)")
    eps_decay_steps: int = setting(20_000, "env steps of the linear epsilon decay (DQN)")
    random_steps: int = setting(10_000, "env steps of uniform random actions (DDPG/TD3)")
    policy_delay: int = setting(2, "TD3 learner updates per actor update")
    optimizer: str = setting("rmsprop", "rmsprop or adam")
    huber_delta: float | None = setting(
        None, "Huber loss threshold, null for a squared TD loss", "a number or null"
    )
    threshold: float | None = setting(
        300.0,
        "eval return defining steps to threshold (gym: ids: the env spec's reward_threshold; "
        "null: none)",
        "a number or null",
    )
    host_workers: int = setting(
        0, "worker processes stepping a gym: env's host envs (0: in this process)"
    )
    mjx_ls_iterations: int | None = setting(
        None,
        "MJX line-search cap for halfcheetah/ant (preset: 4 / 4; null: brax's own, 50 / 4)",
        "an integer or null",
    )
    mjx_iterations: int | None = setting(
        None,
        "MJX Newton-iteration cap for halfcheetah/ant (null: brax's own, 4 / 1)",
        "an integer or null",
    )
    replay_kernels: str = setting(
        "jax",
        "the replay tree's write and sample walk: jax, or pallas (one Pallas kernel each; "
        "the interpreter on a CPU; Triton on a GPU, experimental there: README)",
    )
    run_width: int | None = setting(
        None,
        "runs vmapped together per device; W>=1: a run's result does not depend on its sweep, "
        "0: all in one batch, fastest (null: 1 on CPU, else 0)",
        "an integer or null",
    )
    execution: Execution = dataclasses.field(
        default=Execution(), metadata={"help": "how a step is computed (`Execution`'s keys)"}
    )

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {AGENTS}, got {self.agent!r}")
        for name in ("total_steps", "eval_every", "eval_episodes", "batch_size", "capacity"):
            _check_int(name, getattr(self, name), 1)
        if self.capacity > MAX_CAPACITY:
            raise ValueError(f"capacity={self.capacity} is not allowed; expected at most 2**24")
        if self.batch_size > self.capacity:
            raise ValueError(f"batch_size={self.batch_size} must be <= capacity={self.capacity}")
        if self.total_steps % self.eval_every:
            raise ValueError(
                f"total_steps={self.total_steps} must be a multiple of eval_every={self.eval_every}"
            )
        _check_int("host_workers", self.host_workers, 0)
        for name in ("mjx_ls_iterations", "mjx_iterations"):
            _check_int(name, getattr(self, name), 1, none_ok=True)
            if getattr(self, name) is not None and self.env not in MJX_ENVS:
                raise ValueError(
                    f"{name} applies to halfcheetah and ant only, not env={self.env!r}"
                )
        _check_int("run_width", self.run_width, 0, none_ok=True)
        if self.replay_kernels not in REPLAY_KERNELS:
            raise ValueError(
                f"replay_kernels={self.replay_kernels!r} is not allowed; expected jax or pallas"
            )
        for name in ("learning_starts", "target_period", "eps_decay_steps", "policy_delay"):
            _check_int(name, getattr(self, name), 1)
        _check_int("random_steps", self.random_steps, 0)
        if self.threshold is not None and not math.isfinite(self.threshold):
            raise ValueError(
                f"threshold={self.threshold!r} is not allowed; expected a finite number"
            )
        if self.huber_delta is not None:
            check_number("huber_delta", self.huber_delta)
        if not self.hidden or any(not 1 <= h <= INT32_MAX for h in self.hidden):
            raise ValueError(
                f"hidden={list(self.hidden)} is not allowed; expected a list of integers >= 1"
            )
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"optimizer={self.optimizer!r} is not allowed; expected rmsprop or adam"
            )

    def validate(self) -> TrainConfig:
        """Returns self: a `TrainConfig` is checked when it is made (kept for old callers)."""
        return self


@dataclasses.dataclass(frozen=True)
class TracedConfig:
    """The traced hyperparameters of a run, as Python numbers (one run's values, or a
    preset's defaults). `fper_jax.hparams.HParams.create` turns one into arrays."""

    lr: float = setting(5e-4, "learning rate")
    gamma: float = setting(0.99, "discount")
    tau: float = setting(0.005, "soft target update rate (DDPG/TD3)")
    eps_start: float = setting(1.0, "initial exploration epsilon (DQN)")
    eps_end: float = setting(0.1, "final exploration epsilon (DQN)")
    noise: float = setting(0.1, "Gaussian exploration noise (DDPG/TD3)")
    policy_noise: float = setting(0.2, "TD3 target policy noise")
    noise_clip: float = setting(0.5, "TD3 target noise clip")
    double: bool = setting(False, "Double DQN targets (true/false)")
    # alpha, beta0: Schaul et al.'s proportional-PER values; the paper gives none.
    alpha: float = setting(0.6, "priority exponent")
    beta0: float = setting(0.4, "initial importance-sampling exponent, annealed to 1")
    anneal_beta: bool = setting(
        True, "anneal beta from beta0 to 1 over total_steps (false: fixed at beta0)"
    )
    priority_eps: float = setting(1e-6, "priority epsilon added to |td|")
    mu: float = setting(0.9, "freshness factor(s) in (0, 1] for fper/fper_lp, a list is a grid")

    def __post_init__(self) -> None:
        check_number("lr", self.lr)
        check_number("gamma", self.gamma, 1.0, zero_ok=True)
        check_number("tau", self.tau, 1.0)
        check_number("alpha", self.alpha, 1.0, zero_ok=True)  # 0: uniform, 1: fully by |δ|
        check_number("beta0", self.beta0, 1.0, zero_ok=True)
        check_number("priority_eps", self.priority_eps)
        check_number("eps_start", self.eps_start, 1.0, zero_ok=True)
        check_number("eps_end", self.eps_end, 1.0, zero_ok=True)
        for name in ("noise", "policy_noise", "noise_clip"):
            check_number(name, getattr(self, name), zero_ok=True)
        check_number("mu", self.mu, 1.0)


def variant_flags(variant: str) -> dict[str, bool | str]:
    """The replay flags of ``variant``; ValueError naming the known ones."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; allowed: {', '.join(VARIANTS)}")
    return VARIANTS[variant]


def variant_mu(variant: str, mu: float) -> float:
    """The μ a run of ``variant`` uses: ``mu`` for the fresh variants, 1 for the others (so
    PER is exactly Eq. 9)."""
    return float(mu) if variant_flags(variant)["fresh"] else 1.0


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Which run of a sweep: replay variant, freshness factor and seed."""

    variant: str
    mu: float
    seed: int


def sweep_specs(
    variants: Sequence[str], mus: Sequence[float], seeds: Sequence[int]
) -> list[RunSpec]:
    """The flat runs axis: variants × mu × seeds, in that order.

    Variants that do not use mu (uniform, per, cer, per_lp) appear once per seed with mu = 1,
    so a grid over mu does not repeat identical runs. Raises ValueError for an empty or
    repeating list, an unknown variant or a mu outside (0, 1].
    """
    variants, mus = list(variants), list(mus)
    if not variants or len(set(variants)) != len(variants):
        raise ValueError(f"variant={variants} must be a non-empty list without repeats")
    for variant in variants:
        variant_flags(variant)
    if not mus or len(set(mus)) != len(mus):
        raise ValueError(f"mu={mus} must be a non-empty list without repeats")
    for mu in mus:
        if not (math.isfinite(mu) and 0.0 < mu <= 1.0):
            raise ValueError(f"mu={mu!r} is not allowed; expected a number in (0, 1]")
    specs = []
    for variant in variants:
        variant_mus = mus if VARIANTS[variant]["fresh"] else (1.0,)
        for mu in variant_mus:
            specs.extend(RunSpec(variant, variant_mu(variant, mu), int(seed)) for seed in seeds)
    return specs
