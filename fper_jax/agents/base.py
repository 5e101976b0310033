"""What every agent shares: the stored transition, the traced hyperparameters, the `Agent` record.

An agent is a frozen record of three pure functions (``init``, ``act``, ``learn``) built by a
``make_agent`` factory that fixes everything static (network sizes, schedules in steps, action
space). Everything a user may sweep is a leaf of `AgentHParams`, a traced array, so a stack of
them can be ``vmap``ped over runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from fper_jax.config import TracedConfig


class Transition(NamedTuple):
    """One stored transition; the replay buffer holds a pytree of these with a leading [N] axis."""

    obs: jax.Array  # [*obs_shape] float32: s_{t-1}
    action: jax.Array  # [] int32 (discrete) or [action_dim] float32 (continuous): a_{t-1}
    reward: jax.Array  # [] float32: r_t
    terminated: jax.Array  # [] bool: s_t is terminal, so no bootstrap. Truncation is not stored.
    next_obs: jax.Array  # [*obs_shape] float32: the true s_t (the final obs at an episode's end)


@struct.dataclass
class AgentHParams:
    """Traced agent hyperparameters; every leaf is a scalar array, so runs can be vmapped.

    Build one with `AgentHParams.create`; stack several (``jax.tree.map(jnp.stack, ...)``) to
    vmap a sweep. Fields an agent does not use are ignored by it.
    """

    lr: jax.Array  # [] float32: learning rate of every optimizer of the agent
    gamma: jax.Array  # [] float32: discount factor γ
    tau: jax.Array  # [] float32: soft target rate (DDPG, TD3); DQN copies its target instead
    eps_start: jax.Array  # [] float32: DQN ε-greedy ε at step 0
    eps_end: jax.Array  # [] float32: DQN ε-greedy ε from `eps_decay_steps` on
    noise: jax.Array  # [] float32: Gaussian exploration std, in units of the action half-range
    policy_noise: jax.Array  # [] float32: TD3 target smoothing std, in units of the half-range
    noise_clip: jax.Array  # [] float32: TD3 target smoothing clip, in units of the half-range
    double: jax.Array  # [] bool: Double-DQN targets (online net picks, target net evaluates)

    @classmethod
    def create(
        cls,
        lr: float = TracedConfig.lr,
        gamma: float = TracedConfig.gamma,
        tau: float = TracedConfig.tau,
        eps_start: float = TracedConfig.eps_start,
        eps_end: float = TracedConfig.eps_end,
        noise: float = TracedConfig.noise,
        policy_noise: float = TracedConfig.policy_noise,
        noise_clip: float = TracedConfig.noise_clip,
        double: bool = TracedConfig.double,
    ) -> AgentHParams:
        """Hyperparameters as float32 / bool scalar arrays. Defaults: `fper_jax.config.
        TracedConfig`'s (the paper's Dueling DQN lr 5e-4, γ .99, ε 1.0→0.1; DDPG's τ .005,
        noise 0.1; TD3's smoothing 0.2, clip 0.5 from Fujimoto et al.)."""
        f32 = lambda x: jnp.asarray(x, dtype=jnp.float32)
        return cls(
            lr=f32(lr),
            gamma=f32(gamma),
            tau=f32(tau),
            eps_start=f32(eps_start),
            eps_end=f32(eps_end),
            noise=f32(noise),
            policy_noise=f32(policy_noise),
            noise_clip=f32(noise_clip),
            double=jnp.asarray(double, dtype=jnp.bool_),
        )


@dataclasses.dataclass(frozen=True)
class Agent:
    """An agent's three pure functions; static settings live in their closures.

    - ``init(key, obs_example, hp) -> AgentState``: ``obs_example`` is one observation
      [*obs_shape]; the state is a `flax.struct.dataclass` with the online and target params,
      optimizer states and an update counter.
    - ``act(agent_state, obs, key, step, hp, explore) -> action``: ``obs`` is [*obs_shape] or
      [*batch, *obs_shape]; ``step`` the env step (drives the schedules); ``explore`` a static
      Python bool (True: ε-greedy / random-then-noisy; False: greedy / deterministic).
    - ``learn(agent_state, batch, weights, hp) -> (agent_state, td_error, metrics)``: ``batch``
      a `Transition` with a leading [B] axis, ``weights`` [B] importance weights; ``td_error``
      [B] is the signed TD error δ of each sample, computed with the params before this update
      (what the buffer's ``update`` takes), and ``metrics`` a dict of float32 scalars:
      ``loss/critic``, ``q/mean`` (mean Q(s, a) of the batch), ``td/abs_mean``, and for DDPG /
      TD3 ``loss/actor``.
    - ``lookahead``: None, or a `Lookahead` (DQN's fused update).
    """

    init: Callable[..., Any]
    act: Callable[..., jax.Array]
    learn: Callable[..., tuple[Any, jax.Array, dict[str, jax.Array]]]
    lookahead: Lookahead | None = None


@dataclasses.dataclass(frozen=True)
class Lookahead:
    """An agent's option to value the next step's observation inside ``learn``, from the new
    parameters it has just written, so that the next ``act`` needs no forward pass (the
    training loop carries the values from one step to the next).

    - ``used(batch_size) -> bool``: whether the loop should use the lookahead for batches of
      that size: where ``learn``'s update can give the values without another read of the
      weights. Called where ``learn`` is traced (inside the vmap over runs).
    - ``values(agent_state, obs) -> values``: the values of ``obs`` [*obs_shape] (a forward),
      where no update ran.
    - ``learn(agent_state, batch, weights, hp, next_obs) -> (agent_state, td_error, metrics,
      values)``: ``Agent.learn`` and the new state's values of ``next_obs`` [*obs_shape].
    - ``act(values, key, step, hp, explore) -> action``: ``Agent.act`` from the values of its
      observation.

    The values are not part of the training state: each call of the loop's steps starts from a
    forward (``values``), which may round apart from ``learn``'s.
    """

    used: Callable[[int], bool]
    values: Callable[..., Any]
    learn: Callable[..., tuple[Any, jax.Array, dict[str, jax.Array], Any]]
    act: Callable[..., jax.Array]


def select_tree(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise ``jnp.where(pred, on_true, on_false)`` for two pytrees of one structure.

    Both trees are read and the result written whatever ``pred`` is: for an update that is
    cheap to compute (TD3's delayed actor step) but, for a copy due once in many steps, a full
    read and write of both trees at every step; `copy_when_due` skips that."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def any_run(pred: jax.Array, axis_name: str | None = None) -> jax.Array:
    """[] bool ``pred`` or, with ``axis_name`` (the name of an enclosing ``vmap`` over runs),
    "``pred`` holds for some run of the batch" (a ``psum``): unbatched either way where ``pred``
    is, so a ``lax.cond`` on it stays a branch under the ``vmap`` instead of a select."""
    if axis_name is None:
        return pred
    return jax.lax.psum(pred.astype(jnp.int32), axis_name) > 0


def copy_when_due(due: jax.Array, source: Any, current: Any, axis_name: str | None = None) -> Any:
    """``source`` where ``due``, else ``current`` (e.g. DQN's hard target copy), with the copy
    in a ``lax.cond`` that runs only on steps where some run is due.

    The cond's predicate must be unbatched, or ``vmap`` turns the cond into a select that reads
    both trees at every step: ``due`` itself when ``learn`` runs unbatched (run width 1), or,
    with ``axis_name`` (the name of an enclosing ``vmap`` over runs), `any_run`; inside the
    branch each run still picks by its own ``due``, so runs with different schedules stay
    exact. Under a ``vmap`` without ``axis_name`` this is a select, as `select_tree` is.

    Args:
      due: [] bool, this run's copy is due.
      source, current: pytrees of one structure (online and target params).
      axis_name: the enclosing ``vmap``'s axis name, or None.

    Returns:
      The new ``current``: bit-equal to ``source`` where due, to ``current`` elsewhere.
    """
    return jax.lax.cond(
        any_run(due, axis_name), lambda: select_tree(due, source, current), lambda: current
    )


def computed_where_any(
    pred: jax.Array, compute: Callable[[], Any], axis_name: str | None = None
) -> Any:
    """``compute()`` where some run of the batch has ``pred`` (`any_run`), else zeros of its
    shapes: for a value only the runs with ``pred`` use (Double DQN's online argmax on s_t), so a
    sweep with no such run skips it. Values are bit-equal to ``compute()`` wherever used."""

    def zeros():
        return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(compute))

    return jax.lax.cond(any_run(pred, axis_name), compute, zeros)


def soft_update(online: Any, target: Any, tau: jax.Array) -> Any:
    """Polyak averaging θ' ← τ θ + (1 - τ) θ' (DDPG, TD3 target networks)."""
    return jax.tree.map(lambda p, t: tau * p + (1.0 - tau) * t, online, target)


def make_optimizer(name: str, lr: jax.Array) -> optax.GradientTransformation:
    """The optimizer of a network, with its learning rate held (traced) in its state.

    ``rmsprop`` follows PyTorch's defaults (decay α = 0.99, ε = 1e-8 added outside the square
    root, no momentum, not centred), on the reading that the paper's code used them; optax's own
    defaults (decay 0.9, ε inside the root) would differ. ``adam`` is optax's (= PyTorch's)."""
    if name == "rmsprop":
        factory = optax.inject_hyperparams(optax.rmsprop, static_args=("eps_in_sqrt",))
        return factory(learning_rate=lr, decay=0.99, eps=1e-8, eps_in_sqrt=False)
    if name == "adam":
        return optax.inject_hyperparams(optax.adam)(learning_rate=lr)
    raise ValueError(f"optimizer must be 'rmsprop' or 'adam', got {name!r}")


def with_learning_rate(opt_state: Any, lr: jax.Array) -> Any:
    """Set the learning rate held in an ``inject_hyperparams`` state to ``lr`` (so ``hp.lr`` is
    the one source of truth, also if the caller changes it between calls)."""
    current = opt_state.hyperparams["learning_rate"]
    hyperparams = {**opt_state.hyperparams, "learning_rate": jnp.asarray(lr, current.dtype)}
    return opt_state._replace(hyperparams=hyperparams)


def optimizer_step(
    tx: optax.GradientTransformation, grads: Any, opt_state: Any, params: Any, lr: jax.Array
) -> tuple[Any, Any]:
    """One update of ``params`` by ``grads`` with the learning rate ``lr`` in force.

    Returns:
      (new params, new optimizer state).
    """
    updates, opt_state = tx.update(grads, with_learning_rate(opt_state, lr), params)
    return optax.apply_updates(params, updates), opt_state


def loss_step(
    tx: optax.GradientTransformation,
    loss_fn: Callable[..., tuple[jax.Array, Any]],
    params: Any,
    opt_state: Any,
    lr: jax.Array,
    *args: Any,
) -> tuple[Any, Any, jax.Array, Any]:
    """One optimizer step on ``loss_fn(params, *args) -> (loss, aux)`` (e.g. the IS-weighted
    critic loss of Eq. 6 / Eq. 8).

    Returns:
      (new params, new optimizer state, loss before the step, aux).
    """
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *args)
    new_params, new_opt_state = optimizer_step(tx, grads, opt_state, params, lr)
    return new_params, new_opt_state, loss, aux


def check_obs_shape(obs_shape: Sequence[int]) -> tuple[int, ...]:
    """Validate an observation shape in plain Python; return it as a tuple."""
    try:
        shape = tuple(int(d) for d in obs_shape)
    except TypeError as err:
        raise ValueError(f"obs_shape must be a tuple of ints, got {obs_shape!r}") from err
    if not shape or any(d < 1 for d in shape):
        raise ValueError(f"obs_shape must be a non-empty tuple of positive ints, got {obs_shape!r}")
    return shape


def check_layer_sizes(name: str, sizes: Sequence[int]) -> tuple[int, ...]:
    """Validate hidden layer sizes in plain Python; return them as a tuple."""
    try:
        layers = tuple(int(d) for d in sizes)
    except TypeError as err:
        raise ValueError(f"{name} must be a tuple of ints, got {sizes!r}") from err
    if not layers or any(d < 1 for d in layers):
        raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {sizes!r}")
    return layers


def check_positive_int(name: str, value: int, minimum: int = 1) -> int:
    """Validate a static integer setting in plain Python."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def check_huber_delta(huber_delta: float | None) -> float | None:
    """Validate the optional Huber threshold (None: squared loss)."""
    if huber_delta is not None and not float(huber_delta) > 0:
        raise ValueError(f"huber_delta must be None or > 0, got {huber_delta!r}")
    return None if huber_delta is None else float(huber_delta)


def batch_shape_of(obs: jax.Array, obs_shape: tuple[int, ...]) -> tuple[int, ...]:
    """Leading batch dims of ``obs`` [*batch, *obs_shape] (empty for a single observation)."""
    if obs.shape[obs.ndim - len(obs_shape) :] != obs_shape:
        raise ValueError(f"obs of shape {obs.shape} does not end with obs_shape {obs_shape}")
    return obs.shape[: obs.ndim - len(obs_shape)]
