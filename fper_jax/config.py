"""Static training configuration and traced hyperparameters.

`TrainConfig` fixes shapes and code structure (env, networks, capacity, batch, step counts):
changing one recompiles. `HParams` holds everything a user may sweep as traced arrays, so a
stack of them is ``vmap``ped over runs in one program. `VARIANTS` names the paper's replay
settings as values of those traced flags.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fper_jax.agents.base import AgentHParams
from fper_jax.envs.brax import BRAX_NAMES
from fper_jax.replay import ReplayHParams, make_hparams

AGENTS = ("dueling_dqn", "ddpg", "td3")

# Replay flags per variant. mu is only used by the fper variants; the others run with mu = 1.
# pointer_rule (default "td", the paper's): what the lifetime pointer evicts by.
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


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training setting. Static fields shape the program; the rest are traced defaults.

    Static:
      env: environment name (`fper_jax.envs.names()`).
      agent: one of `AGENTS`.
      total_steps: env steps per run; beta anneals to 1 over them.
      eval_every: env steps between evaluations (total_steps must be a multiple of it).
      eval_episodes: greedy episodes per evaluation (paper: 10).
      batch_size, capacity: replay batch B and buffer size N.
      learning_starts: env steps before the first gradient update.
      hidden: layer widths (DQN torso; DDPG/TD3 actor and critic).
      target_period: learner updates between hard target copies (DQN).
      eps_decay_steps: env steps of the linear epsilon decay (DQN).
      random_steps: env steps of uniform random actions (DDPG/TD3).
      policy_delay: TD3's learner updates per actor update.
      optimizer: "rmsprop" or "adam".
      huber_delta: None for a squared TD loss, else the Huber threshold.
      threshold: eval return whose first crossing defines "steps to threshold".
      host_workers: worker processes stepping a bridged (gym:) env's host envs, for the training
        and the evaluation env each; 0 steps them in this process. Changes speed, not results.
      mjx_ls_iterations, mjx_iterations: halfcheetah / ant on MJX: the constraint solver's
        line-search and Newton-iteration caps (None: the env's own, i.e. brax's stock solver;
        see `envs.brax.make_brax_env`). Caps the solver never reaches change speed and the
        float32 rounding of the physics only.
      run_width: runs vmapped together per device in a sweep (`fper_jax.sharding`): W >= 1
        maps groups of W, so a run's result does not depend on its sweep; 0 vmaps a device's
        runs in one batch (fastest); None: 1 on CPU, 0 elsewhere and for bridged envs.
    Traced defaults (overridable per run through `HParams`):
      lr, gamma, tau, eps_start, eps_end, noise, policy_noise, noise_clip, double, alpha,
      beta0, anneal_beta, priority_eps, mu.
    """

    env: str = "cartpole"
    agent: str = "dueling_dqn"
    total_steps: int = 50_000
    eval_every: int = 1_000
    eval_episodes: int = 10
    batch_size: int = 32
    capacity: int = 10_000
    learning_starts: int = 1_000
    hidden: tuple[int, ...] = (512, 128)
    target_period: int = 500
    eps_decay_steps: int = 20_000
    random_steps: int = 10_000
    policy_delay: int = 2
    optimizer: str = "rmsprop"
    huber_delta: float | None = None
    threshold: float = 300.0
    host_workers: int = 0
    mjx_ls_iterations: int | None = None
    mjx_iterations: int | None = None
    run_width: int | None = None
    lr: float = 5e-4
    gamma: float = 0.99
    tau: float = 0.005
    eps_start: float = 1.0
    eps_end: float = 0.1
    noise: float = 0.1
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    double: bool = False
    alpha: float = 0.6
    beta0: float = 0.4
    anneal_beta: bool = True
    priority_eps: float = 1e-6
    mu: float = 0.9

    def validate(self) -> TrainConfig:
        """Checks the static fields in plain Python; returns self or raises ValueError."""
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {AGENTS}, got {self.agent!r}")
        for name in ("total_steps", "eval_every", "eval_episodes", "batch_size", "capacity"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.batch_size > self.capacity:
            raise ValueError(f"batch_size={self.batch_size} must be <= capacity={self.capacity}")
        if self.total_steps % self.eval_every:
            raise ValueError(
                f"total_steps={self.total_steps} must be a multiple of eval_every={self.eval_every}"
            )
        if not 0.0 < self.mu <= 1.0:
            raise ValueError(f"mu must be in (0, 1], got {self.mu!r}")
        workers = self.host_workers
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
            raise ValueError(f"host_workers must be an int >= 0, got {self.host_workers!r}")
        for name in ("mjx_ls_iterations", "mjx_iterations"):
            cap = getattr(self, name)
            if cap is None:
                continue
            if isinstance(cap, bool) or not isinstance(cap, int) or cap < 1:
                raise ValueError(f"{name} must be an int >= 1 or None, got {cap!r}")
            if self.env not in BRAX_NAMES:
                raise ValueError(
                    f"{name} applies to halfcheetah and ant only, not env={self.env!r}"
                )
        width = self.run_width
        if width is not None and (type(width) is not int or width < 0):
            raise ValueError(f"run_width must be an int >= 0 or None, got {width!r}")
        if self.learning_starts < 1:
            raise ValueError(f"learning_starts must be >= 1, got {self.learning_starts!r}")
        return self


@struct.dataclass
class HParams:
    """Everything traced in a run: replay and agent hyperparameters and the IS schedule start.

    Every leaf is a scalar array ([R] when stacked for a sweep of R runs).
    """

    replay: ReplayHParams
    agent: AgentHParams
    beta0: jax.Array  # [] float32, IS exponent at step 0, annealed linearly to 1
    anneal_beta: jax.Array  # [] bool, anneal beta to 1 over total_steps (else fixed at beta0)


def make_run_hparams(config: TrainConfig, variant: str, mu: float | None = None) -> HParams:
    """Traced hyperparameters of one run of ``variant`` (one of `VARIANTS`).

    Args:
      config: the training setting (traced defaults come from it).
      variant: replay variant name.
      mu: freshness factor for the fper variants (default ``config.mu``); ignored (1.0) for
        the others, so PER is exactly Eq. (9).

    Returns:
      ``HParams`` with scalar leaves.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    flags = VARIANTS[variant]
    mu = config.mu if mu is None else mu
    if not 0.0 < mu <= 1.0:
        raise ValueError(f"mu must be in (0, 1], got {mu!r}")
    replay_hp = make_hparams(
        mu=mu if flags["fresh"] else 1.0,
        alpha=config.alpha,
        eps=config.priority_eps,
        prioritized=flags["prioritized"],
        combined=flags["combined"],
        lifetime_pointer=flags["lifetime_pointer"],
        pointer_rule=flags.get("pointer_rule", "td"),
    )
    agent_hp = AgentHParams.create(
        lr=config.lr,
        gamma=config.gamma,
        tau=config.tau,
        eps_start=config.eps_start,
        eps_end=config.eps_end,
        noise=config.noise,
        policy_noise=config.policy_noise,
        noise_clip=config.noise_clip,
        double=config.double,
    )
    return HParams(
        replay=replay_hp,
        agent=agent_hp,
        beta0=jnp.asarray(config.beta0, jnp.float32),
        anneal_beta=jnp.asarray(config.anneal_beta, bool),
    )


def stack(trees: list) -> object:
    """Stacks a list of same-structure pytrees along a new leading runs axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)
