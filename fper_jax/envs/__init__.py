"""Environments behind one functional interface: `make(name) -> Env`.

Names: "cartpole" (native JAX CartPole-v1), "halfcheetah" and "ant" (brax, MJX backend),
"lunarlander" (alias of "gym:LunarLander-v3") and "gym:<any gymnasium id>" (host bridge).
"""

from __future__ import annotations

from fper_jax.config import ENV_ALIASES as ALIASES
from fper_jax.config import GYM_PREFIX
from fper_jax.envs.base import Env, EnvSpec, TimeStep
from fper_jax.envs.brax import BRAX_NAMES

__all__ = ["Env", "EnvSpec", "TimeStep", "describe", "make", "names"]


def names() -> tuple[str, ...]:
    """The names `make` accepts; "gym:<id>" stands for any gymnasium id."""
    return ("cartpole", "halfcheetah", "ant", *ALIASES, f"{GYM_PREFIX}<gymnasium id>")


def make(
    name: str,
    host_workers: int = 0,
    mjx_ls_iterations: int | None = None,
    mjx_iterations: int | None = None,
) -> Env:
    """Builds an environment by name.

    Each call for a bridged ("gym:...") env creates its own host-side pool, so make one Env for
    training and another for evaluation.

    Args:
      name: one of `names()`.
      host_workers: for bridged envs, worker processes stepping the host envs (0: this process;
        see `gym_bridge.make_gym_env`). Must be 0 for the JAX envs.
      mjx_ls_iterations: for the brax envs, the MJX solver's line-search cap
        (`brax.make_brax_env`'s `ls_iterations`; None: the env's own). Must be None otherwise.
      mjx_iterations: for the brax envs, the MJX solver's Newton-iteration cap
        (`brax.make_brax_env`'s `iterations`; None: the env's own). Must be None otherwise.
    Returns:
      Env with single-run `reset(key)` and auto-resetting `step(state, action, key)`.
    Raises:
      ValueError: unknown name, or a gymnasium id that cannot be made.
    """
    name = ALIASES.get(name, name)
    bridged = name.startswith(GYM_PREFIX) and len(name) > len(GYM_PREFIX)
    if host_workers and not bridged:
        raise ValueError(
            f"host_workers={host_workers!r} applies to gym:<id> envs only, not {name!r}"
        )
    for key, value in (
        ("mjx_ls_iterations", mjx_ls_iterations),
        ("mjx_iterations", mjx_iterations),
    ):
        if value is not None and name not in BRAX_NAMES:
            raise ValueError(f"{key}={value!r} applies to halfcheetah and ant only, not {name!r}")
    if name == "cartpole":
        from fper_jax.envs.cartpole import make_cartpole

        return make_cartpole()
    if name in BRAX_NAMES:
        from fper_jax.envs.brax import make_brax_env

        return make_brax_env(name, ls_iterations=mjx_ls_iterations, iterations=mjx_iterations)
    if bridged:
        from fper_jax.envs.gym_bridge import make_gym_env

        return make_gym_env(name[len(GYM_PREFIX) :], host_workers=host_workers)
    raise ValueError(f"unknown env {name!r}; known: {', '.join(names())}")


def describe(name: str) -> tuple[EnvSpec | None, bool]:
    """(spec, short step) of the env `make(name)` builds, without building its simulator or
    host pool: the spec (None for the brax envs, continuous) and whether it is stepped on the
    device with a cheap reset (neither MJX's ``step_no_reset`` nor the host bridge), for
    choosing how a step is computed before the env exists (`fper_jax.execution`)."""
    name = ALIASES.get(name, name)
    if name == "cartpole":
        from fper_jax.envs.cartpole import SPEC

        return SPEC, True
    if name in BRAX_NAMES:
        return None, False
    if name.startswith(GYM_PREFIX) and len(name) > len(GYM_PREFIX):
        from fper_jax.envs import gym_bridge, host_envs

        gym_env = host_envs.make_host_env(name[len(GYM_PREFIX) :], {})
        try:
            return gym_bridge.spec_from_gym_env(name, gym_env, None), False
        finally:
            gym_env.close()
    raise ValueError(f"unknown env {name!r}; known: {', '.join(names())}")
