"""Dueling DQN (Wang et al. 2016) with optional Double-DQN targets, as in the paper's Sec. 5.1.

Network: a shared ReLU torso (paper: 512 -> 128) and linear value / advantage heads combined by
Eq. (4). Loss: IS-weighted ½ δ² of the Eq. (8) TD error. Target network: a hard copy of the
online params every ``target_period`` learner updates (the paper says "from time to time").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from fper_jax.agents import dense_rmsprop, fused_dqn, fused_layers
from fper_jax.agents.base import (
    Agent,
    AgentHParams,
    Lookahead,
    Transition,
    batch_shape_of,
    check_huber_delta,
    check_layer_sizes,
    check_obs_shape,
    check_positive_int,
    computed_where_any,
    copy_when_due,
    loss_step,
    make_optimizer,
    optimizer_step,
)
from fper_jax.agents.losses import discount, dqn_td_error, weighted_td_loss
from fper_jax.agents.networks import DuelingQNetwork, flatten_obs
from fper_jax.config import TrainConfig


@struct.dataclass
class DQNState:
    """Learner state of one Dueling DQN run."""

    params: Any  # pytree of float32: online Q-network
    target_params: Any  # pytree of float32: target Q-network (hard copy of `params`)
    opt_state: Any  # optax state of the Q-network optimizer; holds the learning rate
    update_count: jax.Array  # [] int32: learner updates done so far


def linear_epsilon(
    step: jax.Array, eps_start: jax.Array, eps_end: jax.Array, decay_steps: int
) -> jax.Array:
    """ε of the ε-greedy policy: linear from ``eps_start`` at step 0 to ``eps_end`` at
    ``decay_steps``, constant after (paper: 1.0 -> 0.1 over 20,000 steps).

    Args:
      step: [] int env step.
      eps_start, eps_end: [] float.
      decay_steps: static int >= 1.

    Returns:
      [] float32 ε.
    """
    fraction = jnp.clip(jnp.asarray(step, jnp.float32) / decay_steps, 0.0, 1.0)
    return eps_start + fraction * (eps_end - eps_start)


JOINT_FORWARD_MAX_RUNS = 8
"""The widest vmap of runs (per device) that `make_agent`'s ``joint_forward`` defaults to on a
GPU (measured in experiments/benchmarks/RESULTS.md: a gain at few runs, a loss from 64)."""

FUSED_RMSPROP_ON_GPU = False
"""`make_agent`'s ``fused_rmsprop`` default on a GPU (with RMSprop): off until it is measured
there against the optax step (experiments/benchmarks/dense_rmsprop.py, train_throughput.py)."""

FUSED_RMSPROP_KERNEL = dense_rmsprop.DEFAULT_KERNEL
"""The fused step's tiles, warps, aliasing and gradient (`dense_rmsprop.Kernel`)."""
FUSED_RMSPROP_AFTER_BACKWARD = True
"""Where the backward is not split at the fused layer: an in-place kernel (not ``grad_by`` xla)
ordered after the backward, whose dz Wᵀ reads the old W (`fused_layers.dense_steps`'
``after``), so that XLA need not copy W and ν for it; False: no order. Whether this removes
the copies seen on a GPU is not yet measured."""
FUSED_RMSPROP_INPUT_GRAD = False
"""`make_agent`'s ``fused_input_grad`` default: off until measured on a GPU."""
SPLIT_MAX_WIDTH = 128
"""The widest layer ``fused_input_grad`` splits the backward at (a tile spans its columns)."""
FUSED_UPDATE_ON_GPU = True
"""`make_agent`'s ``fused_update`` default on a GPU, for at least `FUSED_UPDATE_MIN_RUNS` runs
(the named vmap's width; 1 without one)."""
FUSED_UPDATE_MIN_RUNS = 1
"""The narrowest vmap of runs (per device; 1 without a vmap) that ``fused_update`` defaults to
on a GPU (measured in experiments/benchmarks/RESULTS.md: a gain from 1 to 1,024 runs)."""
FUSED_UPDATE_KERNEL = fused_dqn.DEFAULT_KERNEL
"""The `fused_dqn.Kernel` of ``fused_update``, wider than `FUSED_UPDATE_NARROW_RUNS`."""
FUSED_UPDATE_NARROW_KERNEL = fused_dqn.NARROW_KERNEL
"""The kernel at up to `FUSED_UPDATE_NARROW_RUNS` runs where it takes the network (else
`FUSED_UPDATE_KERNEL`); None: `FUSED_UPDATE_KERNEL` at every width. A vmap without a name
counts as one run."""
FUSED_UPDATE_NARROW_RUNS = 8
"""The widest vmap (per device) of `FUSED_UPDATE_NARROW_KERNEL` (faster at 1, 4 and 8 runs;
9 to 15 not measured)."""
ACT_AHEAD = True
"""`make_agent`'s ``act_ahead`` default (a gain at 1 to 1,024 runs on an H200, RESULTS.md)."""


def fused_update_kernel(
    runs: int, supports: Callable[[fused_dqn.Kernel], bool]
) -> fused_dqn.Kernel:
    """The `fused_dqn.Kernel` of ``fused_update`` for a vmap of ``runs`` runs: the narrow
    kernel up to `FUSED_UPDATE_NARROW_RUNS` where ``supports(kernel)``, else
    `FUSED_UPDATE_KERNEL`."""
    narrow = FUSED_UPDATE_NARROW_KERNEL
    if narrow is not None and runs <= FUSED_UPDATE_NARROW_RUNS and supports(narrow):
        return narrow
    return FUSED_UPDATE_KERNEL


def make_agent(
    obs_shape: Sequence[int],
    num_actions: int,
    torso: Sequence[int] = TrainConfig.hidden,
    target_period: int = TrainConfig.target_period,
    eps_decay_steps: int = TrainConfig.eps_decay_steps,
    optimizer: str = TrainConfig.optimizer,
    huber_delta: float | None = None,
    axis_name: str | None = None,
    joint_forward: bool | None = None,
    fused_rmsprop: bool | None = None,
    fused_input_grad: bool | None = None,
    fused_update: bool | None = None,
    act_ahead: bool | None = None,
) -> Agent:
    """Build a Dueling DQN agent.

    Args:
      obs_shape: shape of one observation, e.g. (4,) for CartPole.
      num_actions: number of discrete actions (>= 2).
      torso: widths of the shared ReLU layers (paper: (512, 128)).
      target_period: learner updates between hard target copies (not given in the paper).
      eps_decay_steps: env steps over which ε decays linearly (paper: 20,000).
      optimizer: "rmsprop" (paper; PyTorch defaults, see `base.make_optimizer`) or "adam".
      huber_delta: None for the squared TD loss (default), else the Huber threshold.
      axis_name: the name of the ``vmap`` over runs that ``learn`` is called under, if any: the
        target copy then runs only on updates where some run of the batch is due
        (`base.copy_when_due`), not as a select of both networks at every update, and the
        online net's forward pass on s_t (without ``joint_forward``) only where some run uses
        Double DQN (`base.computed_where_any`).
      joint_forward: the online net's forward passes on s_{t-1} (the loss's) and on s_t
        (Double DQN's argmax) as one forward of the 2B states, with no conditional around the
        s_t half: fewer kernels (and, where some run is Double DQN, one read of the weights
        fewer), but B more rows in the loss's forward and backward (the s_t half's gradient
        is zero), also where no run needs them. That pays where kernels, not bytes, bound
        the step: few runs. None (default): on
        where the backend is not the CPU and ``learn`` runs under the named vmap
        ``axis_name`` of at most `JOINT_FORWARD_MAX_RUNS` runs; off on the CPU, where two
        forwards keep earlier results bit-equal (XLA:CPU rounds a row of a 2B-row matmul
        apart from the same row of a B-row one). The results differ only by that rounding.
      fused_rmsprop: the RMSprop step of each torso layer's weights that
        `dense_rmsprop.supports` (the paper's [512, 128] layer at batch 32) as one kernel
        that computes the weight gradient xᵀ dz per tile (`dense_rmsprop.dense_rmsprop_step`
        with `FUSED_RMSPROP_KERNEL`; the Pallas interpreter on a CPU), instead of XLA's
        gradient kernel and optax's update: a write and a read of the gradient fewer. Needs
        ``optimizer="rmsprop"``. None (default): `FUSED_RMSPROP_ON_GPU` on a GPU with
        RMSprop, else off. The results differ from optax's by float rounding only.
      fused_input_grad: with ``fused_rmsprop``, where one layer is fused and it is at most
        `SPLIT_MAX_WIDTH` wide (a power of two: a tile spans it), split the backward at it:
        the kernel also computes the gradient for the layer below, dx = dz Wᵀ, from the W
        it reads anyway (`fused_layers.split_value_and_grad`), one more read of W fewer.
        None (default): `FUSED_RMSPROP_INPUT_GRAD`.
      fused_update: the whole update (forwards, δ, loss, backward, RMSprop) in Pallas kernels
        (`fused_dqn.update` with `fused_update_kernel`'s; the Pallas interpreter on a CPU)
        where `fused_dqn.supports` the network and batch; it takes precedence over
        ``fused_rmsprop``. Needs ``optimizer="rmsprop"``; True with a network it does not take
        raises in ``learn``. None (default): `FUSED_UPDATE_ON_GPU` on a GPU with RMSprop, where
        supported and ``learn`` runs on at least `FUSED_UPDATE_MIN_RUNS` runs (the named
        vmap ``axis_name``'s width, or 1). The results differ from optax's by float rounding
        only.
      act_ahead: where ``learn`` is the fused update, the agent's `Lookahead` tells the loop
        to use it: the torso's kernel also sums the next step's forward on s_t from the new
        weights it holds (`fused_dqn.update`'s ``act_obs``), so the next ``act`` reads no
        weights but the heads'. None (default): `ACT_AHEAD`. The greedy actions differ only
        where Q(s_t, ·)'s rounding breaks a near tie.

    Returns:
      An `Agent` whose state is a `DQNState` and whose actions are int32.

    Example:
      >>> agent = make_agent((4,), 2)
      >>> hp = AgentHParams.create()
      >>> state = agent.init(jax.random.key(0), jnp.zeros(4), hp)
      >>> action = agent.act(state, jnp.zeros(4), jax.random.key(1), 0, hp, explore=True)
    """
    obs_shape = check_obs_shape(obs_shape)
    num_actions = check_positive_int("num_actions", num_actions, minimum=2)
    torso = check_layer_sizes("torso", torso)
    target_period = check_positive_int("target_period", target_period)
    eps_decay_steps = check_positive_int("eps_decay_steps", eps_decay_steps)
    huber_delta = check_huber_delta(huber_delta)
    make_optimizer(optimizer, 1e-3)  # validates the name before anything is traced
    if fused_rmsprop and optimizer != "rmsprop":
        raise ValueError(f"fused_rmsprop needs optimizer 'rmsprop', got {optimizer!r}")
    if fused_update and optimizer != "rmsprop":
        raise ValueError(f"fused_update needs optimizer 'rmsprop', got {optimizer!r}")
    # The torso's Dense layers: path in the network -> (fan_in, fan_out).
    torso_layers = {
        ("MLP_0", f"Dense_{i}"): sides
        for i, sides in enumerate(zip((math.prod(obs_shape), *torso[:-1]), torso, strict=True))
    }

    network = DuelingQNetwork(torso=torso, num_actions=num_actions, obs_ndim=len(obs_shape))

    def use_joint_forward() -> bool:
        """``joint_forward``, or its default (inside ``learn``: the vmap's width is known)."""
        if joint_forward is not None:
            return joint_forward
        if jax.default_backend() == "cpu" or axis_name is None:
            return False
        return jax.lax.axis_size(axis_name) <= JOINT_FORWARD_MAX_RUNS

    def layers_to_fuse(batch_size: int) -> dict[fused_layers.Path, int]:
        """The layers whose RMSprop step is `dense_rmsprop`'s: path -> width."""
        on = fused_rmsprop
        if on is None:
            on = FUSED_RMSPROP_ON_GPU and optimizer == "rmsprop" and jax.default_backend() == "gpu"
        if not on:
            return {}
        return {
            path: fan_out
            for path, (fan_in, fan_out) in torso_layers.items()
            if dense_rmsprop.supports(batch_size, fan_in, fan_out, FUSED_RMSPROP_KERNEL)
        }

    def runs() -> int:
        """The width of the vmap over runs ``learn`` is traced in (1 without one)."""
        return 1 if axis_name is None else jax.lax.axis_size(axis_name)

    def update_kernel(batch_size: int) -> fused_dqn.Kernel:
        """``fused_update``'s kernel at this width (`fused_update_kernel`)."""
        obs_dim = math.prod(obs_shape)
        return fused_update_kernel(
            runs(), lambda k: fused_dqn.supports(obs_dim, torso, num_actions, batch_size, k)
        )

    def use_fused_update(batch_size: int) -> bool:
        """Whether ``learn`` is `fused_dqn.update` (``fused_update`` or its default)."""
        kernel = update_kernel(batch_size)
        supported = fused_dqn.supports(math.prod(obs_shape), torso, num_actions, batch_size, kernel)
        if fused_update is None:
            on_gpu = optimizer == "rmsprop" and jax.default_backend() == "gpu"
            wide = runs() >= FUSED_UPDATE_MIN_RUNS
            return FUSED_UPDATE_ON_GPU and on_gpu and supported and wide
        if fused_update and not supported:
            raise ValueError(
                f"fused_update takes {fused_dqn.requirements(kernel)}; got torso "
                f"{torso}, batch {batch_size}, observation {obs_shape}, {num_actions} actions"
            )
        return fused_update

    def fused_step(
        state: DQNState,
        batch: Transition,
        weights: jax.Array,
        hp: AgentHParams,
        act_obs: jax.Array | None = None,
    ):
        """(params, opt_state, loss, δ, Q(s, a), act_sums) of `fused_dqn.update`."""
        out = fused_dqn.update(
            state.params,
            state.target_params,
            fused_layers.rmsprop_nu(state.opt_state),
            flatten_obs(batch.obs, len(obs_shape)),
            flatten_obs(batch.next_obs, len(obs_shape)),
            batch.action,
            batch.reward,
            discount(hp.gamma, batch.terminated),
            weights,
            hp.lr,
            hp.double,
            huber_delta=huber_delta,
            kernel=update_kernel(batch.action.shape[0]),
            act_obs=act_obs,
        )
        opt_state = fused_layers.stepped_state(state.opt_state, hp.lr, out.nu)
        return out.params, opt_state, out.loss, out.td_error, out.q_taken, out.act_sums

    def init(key: jax.Array, obs_example: jax.Array, hp: AgentHParams) -> DQNState:
        batch_shape_of(obs_example, obs_shape)
        params = network.init(key, obs_example)
        opt_state = make_optimizer(optimizer, hp.lr).init(params)
        return DQNState(
            params=params,
            target_params=params,
            opt_state=opt_state,
            update_count=jnp.zeros((), jnp.int32),
        )

    def act(
        state: DQNState,
        obs: jax.Array,
        key: jax.Array,
        step: jax.Array,
        hp: AgentHParams,
        explore: bool,
    ) -> jax.Array:
        return act_on_values(values(state, obs), key, step, hp, explore)

    def act_on_values(
        q: jax.Array, key: jax.Array, step: jax.Array, hp: AgentHParams, explore: bool
    ) -> jax.Array:
        """``act`` from Q(s, ·) [*batch, A]: the greedy action, or ε-greedy's."""
        batch_shape = q.shape[:-1]
        greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
        if not explore:
            return greedy
        k_coin, k_random = jax.random.split(key)
        epsilon = linear_epsilon(step, hp.eps_start, hp.eps_end, eps_decay_steps)
        random_action = jax.random.randint(k_random, batch_shape, 0, num_actions, jnp.int32)
        take_random = jax.random.uniform(k_coin, batch_shape) < epsilon
        return jnp.where(take_random, random_action, greedy)

    def loss_obs(batch: Transition, q_t_online) -> jax.Array:
        """The loss's forward's states: s_{t-1}, and with joint_forward s_t after them."""
        if q_t_online is None:
            return jnp.concatenate([batch.obs, batch.next_obs])
        return batch.obs

    def loss_fn(
        params,
        batch: Transition,
        weights,
        q_t_target,
        q_t_online,
        hp: AgentHParams,
        probes,
        replace=False,
    ):
        """(loss, (δ, Q(s, a), the probed layers' inputs)); ``probes``: `fused_layers`'."""
        obs = loss_obs(batch, q_t_online)
        if probes:
            q, inputs = fused_layers.apply_probed(network, params, probes, obs, replace=replace)
        else:
            q, inputs = network.apply(params, obs), {}
        if q_t_online is None:  # joint_forward: Q(s_t, ·) from the same forward, no gradient
            q_tm1, q_t_online = jnp.split(q, 2)
            q_t_online = jax.lax.stop_gradient(q_t_online)
        else:
            q_tm1 = q
        td_error = jax.vmap(dqn_td_error, in_axes=(0, 0, 0, 0, 0, 0, None))(
            q_tm1,
            batch.action,
            batch.reward,
            discount(hp.gamma, batch.terminated),
            q_t_target,
            q_t_online,
            hp.double,
        )
        q_taken = jnp.take_along_axis(q_tm1, batch.action[:, None], axis=-1)[:, 0]
        return weighted_td_loss(td_error, weights, huber_delta), (td_error, q_taken, inputs)

    def fused_grads(state: DQNState, loss_args: tuple, fused: dict, hp: AgentHParams):
        """((loss, (δ, Q(s, a))), grads, {path: (W, ν)}): the loss's gradient and the fused
        layers' RMSprop steps (``fused``: `layers_to_fuse`'s), for `fused_layers.replace_steps`
        after optax's step."""
        batch, q_t_online = loss_args[0], loss_args[3]
        obs = loss_obs(batch, q_t_online)  # B rows, or 2B with joint_forward
        probes = {path: jnp.zeros((obs.shape[0], width)) for path, width in fused.items()}
        split = FUSED_RMSPROP_INPUT_GRAD if fused_input_grad is None else fused_input_grad
        width = max(fused.values())
        if (
            split
            and len(fused) == 1
            and width <= SPLIT_MAX_WIDTH
            and dense_rmsprop.power_of_two(width)
        ):
            (path,) = fused

            def input_fn(params):  # the layer's input (what its output feeds is dead code)
                _, inputs = fused_layers.apply_probed(network, params, probes, obs, replace=True)
                return inputs[path]

            def loss_of(params, z):
                loss, (td_error, q_taken, _) = loss_fn(params, *loss_args, {path: z}, replace=True)
                return loss, (td_error, q_taken)

            loss_aux, grads, step = fused_layers.split_value_and_grad(
                loss_of,
                input_fn,
                state.params,
                path,
                fused_layers.kernel_nu(state.opt_state, path),
                hp.lr,
                FUSED_RMSPROP_KERNEL,
            )
            return loss_aux, grads, {path: step}
        batch_size = batch.action.shape[0]
        kernel = FUSED_RMSPROP_KERNEL
        ordered = FUSED_RMSPROP_AFTER_BACKWARD and kernel.in_place and kernel.grad_by != "xla"
        (loss, (td_error, q_taken, inputs)), (grads, dz) = jax.value_and_grad(
            loss_fn, argnums=(0, 6), has_aux=True
        )(state.params, *loss_args, probes)
        steps = fused_layers.dense_steps(
            state.params,
            state.opt_state,
            {path: x[:batch_size] for path, x in inputs.items()},  # s_{t-1}'s rows
            {path: d[:batch_size] for path, d in dz.items()},
            hp.lr,
            kernel,
            after=fused_layers.without_kernels(grads, list(fused)) if ordered else None,
        )
        return (loss, (td_error, q_taken)), grads, steps

    def learn(
        state: DQNState, batch: Transition, weights: jax.Array, hp: AgentHParams
    ) -> tuple[DQNState, jax.Array, dict[str, jax.Array]]:
        chex.assert_rank([batch.action, batch.reward, batch.terminated, weights], 1)
        if use_fused_update(batch.action.shape[0]):
            params, opt_state, loss, td_error, q_taken, _ = fused_step(state, batch, weights, hp)
            return finish(state, params, opt_state, loss, td_error, q_taken)
        tx = make_optimizer(optimizer, hp.lr)
        # The bootstrap side of Eq. (8) carries no gradient: computed outside the loss, and the
        # online net's Q(s_t, ·) in the loss's forward (joint_forward, cut off there) or only
        # where some run of the batch uses Double DQN's argmax.
        q_t_target = network.apply(state.target_params, batch.next_obs)
        q_t_online = (
            None
            if use_joint_forward()
            else computed_where_any(
                hp.double, lambda: network.apply(state.params, batch.next_obs), axis_name
            )
        )
        batch_size = batch.action.shape[0]
        fused = layers_to_fuse(batch_size)
        loss_args = (batch, weights, q_t_target, q_t_online, hp)
        if not fused:
            params, opt_state, loss, (td_error, q_taken, _) = loss_step(
                tx, loss_fn, state.params, state.opt_state, hp.lr, *loss_args, {}
            )
        else:
            # optax steps all parameters; the fused layers' weights and ν are then replaced
            # (so XLA drops optax's update of them and their gradient kernels as dead code).
            (loss, (td_error, q_taken)), grads, steps = fused_grads(state, loss_args, fused, hp)
            params, opt_state = optimizer_step(tx, grads, state.opt_state, state.params, hp.lr)
            params, opt_state = fused_layers.replace_steps(params, opt_state, steps)
        return finish(state, params, opt_state, loss, td_error, q_taken)

    def finish(state: DQNState, params, opt_state, loss, td_error, q_taken):
        """``learn``'s result from the new params and optimizer state: the target copy where
        due, the update count, the metrics."""
        update_count = state.update_count + 1
        copy_target = update_count % target_period == 0
        new_state = DQNState(
            params=params,
            target_params=copy_when_due(copy_target, params, state.target_params, axis_name),
            opt_state=opt_state,
            update_count=update_count,
        )
        metrics = {
            "loss/critic": loss,
            "q/mean": jnp.mean(q_taken),
            "td/abs_mean": jnp.mean(jnp.abs(td_error)),
        }
        return new_state, td_error, metrics

    def uses_lookahead(batch_size: int) -> bool:
        """``act_ahead`` (or its default) where ``learn`` is the fused update."""
        on = ACT_AHEAD if act_ahead is None else act_ahead
        return on and use_fused_update(batch_size)

    def values(state: DQNState, obs: jax.Array) -> jax.Array:
        """Q(s, ·) [*batch, A] of the online net."""
        batch_shape_of(obs, obs_shape)
        return network.apply(state.params, obs)

    def learn_ahead(
        state: DQNState,
        batch: Transition,
        weights: jax.Array,
        hp: AgentHParams,
        next_obs: jax.Array,
    ) -> tuple[DQNState, jax.Array, dict[str, jax.Array], jax.Array]:
        """``learn`` and the new online net's Q(s, ·) [A] of ``next_obs`` [*obs_shape]: from
        the fused update's sums where ``learn`` is that update, else a forward."""
        chex.assert_rank([batch.action, batch.reward, batch.terminated, weights], 1)
        batch_shape_of(next_obs, obs_shape)
        if not use_fused_update(batch.action.shape[0]):
            new_state, td_error, metrics = learn(state, batch, weights, hp)
            return new_state, td_error, metrics, values(new_state, next_obs)
        act_obs = flatten_obs(next_obs, len(obs_shape))
        params, opt_state, loss, td_error, q_taken, act_sums = fused_step(
            state, batch, weights, hp, act_obs
        )
        new_state, td_error, metrics = finish(state, params, opt_state, loss, td_error, q_taken)
        return new_state, td_error, metrics, fused_dqn.q_values(params, act_sums)

    lookahead = Lookahead(used=uses_lookahead, values=values, learn=learn_ahead, act=act_on_values)
    return Agent(init=init, act=act, learn=learn, lookahead=lookahead)
