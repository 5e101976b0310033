"""Dueling DQN (Wang et al. 2016) with optional Double-DQN targets, as in the paper's Sec. 5.1.

Network: a shared ReLU torso (paper: 512 -> 128) and linear value / advantage heads combined by
Eq. (4). Loss: IS-weighted ½ δ² of the Eq. (8) TD error. Target network: a hard copy of the
online params every ``target_period`` learner updates (the paper says "from time to time").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from fper_jax import execution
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


KERNELS = {"wide": fused_dqn.DEFAULT_KERNEL, "narrow": fused_dqn.NARROW_KERNEL}
"""The fused update's kernels by `fper_jax.execution.Execution.update_kernel` name."""
SPLIT_MAX_WIDTH = 128
"""The widest layer ``fused_input_grad`` splits the backward at (a tile spans its columns)."""


def kernels_fitting(
    obs_shape: Sequence[int], num_actions: int, torso: Sequence[int], batch_size: int
) -> tuple[str, ...]:
    """The names of `KERNELS` whose fused update takes this network and batch."""
    obs_dim = math.prod(obs_shape)
    return tuple(
        name
        for name, kernel in KERNELS.items()
        if fused_dqn.supports(obs_dim, tuple(torso), num_actions, batch_size, kernel)
    )


def make_agent(
    obs_shape: Sequence[int],
    num_actions: int,
    torso: Sequence[int] = TrainConfig.hidden,
    target_period: int = TrainConfig.target_period,
    eps_decay_steps: int = TrainConfig.eps_decay_steps,
    optimizer: str = TrainConfig.optimizer,
    huber_delta: float | None = None,
    axis_name: str | None = None,
    joint_forward: bool | None = False,
    fused_rmsprop: bool = False,
    fused_input_grad: bool = False,
    fused_update: bool = False,
    update_kernel: str | fused_dqn.Kernel = "auto",
    act_ahead: bool = False,
    rmsprop_kernel: dense_rmsprop.Kernel = dense_rmsprop.DEFAULT_KERNEL,
    rmsprop_after_backward: bool = True,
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
        s_t half: fewer kernels, but B more rows in the loss's forward and backward. None: on
        where ``learn`` runs under the named vmap ``axis_name`` of at most
        `fper_jax.execution.JOINT_FORWARD_MAX_RUNS` runs (`execution.joint_forward_for`).
        XLA:CPU rounds a row of a 2B-row matmul apart from the same row of a B-row one, so the
        results differ by that rounding.
      fused_rmsprop: the RMSprop step of each torso layer's weights that
        `dense_rmsprop.supports` as one kernel that computes the weight gradient xᵀ dz per
        tile (`dense_rmsprop.dense_rmsprop_step` with ``rmsprop_kernel``; the Pallas
        interpreter on a CPU), instead of XLA's gradient kernel and optax's update. Needs
        ``optimizer="rmsprop"``. The results differ from optax's by float rounding only.
      fused_input_grad: with ``fused_rmsprop``, where one layer is fused and it is at most
        `SPLIT_MAX_WIDTH` wide (a power of two), split the backward at it: the kernel also
        computes dx = dz Wᵀ for the layer below (`fused_layers.split_value_and_grad`).
      fused_update: the whole update (forwards, δ, loss, backward, RMSprop) in Pallas kernels
        (`fused_dqn.update`; the Pallas interpreter on a CPU); it takes precedence over
        ``fused_rmsprop``. Needs ``optimizer="rmsprop"`` and a network `kernels_fitting`
        takes (else ``learn`` raises). The results differ from optax's by float rounding only.
      update_kernel: the fused update's kernel: a `fused_dqn.Kernel`, a name of `KERNELS`, or
        "auto": `execution.update_kernel_for` the width of the vmap ``axis_name`` (1 without
        one).
      act_ahead: with ``fused_update``, the agent's `Lookahead` tells the loop to use it: the
        torso's kernel also sums the next step's forward on s_t from the new weights it holds
        (`fused_dqn.update`'s ``act_obs``), so the next ``act`` reads no weights but the
        heads'. The greedy actions differ only where Q(s_t, ·)'s rounding breaks a near tie.
      rmsprop_kernel: ``fused_rmsprop``'s tiles, warps, aliasing and gradient.
      rmsprop_after_backward: where the backward is not split at the fused layer, order the
        in-place kernel after the backward (`fused_layers.dense_steps`' ``after``).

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
    named = isinstance(update_kernel, str)
    if named and update_kernel != "auto" and update_kernel not in KERNELS:
        raise ValueError(f"update_kernel must be auto or one of {tuple(KERNELS)}")
    # The torso's Dense layers: path in the network -> (fan_in, fan_out).
    torso_layers = {
        ("MLP_0", f"Dense_{i}"): sides
        for i, sides in enumerate(zip((math.prod(obs_shape), *torso[:-1]), torso, strict=True))
    }

    network = DuelingQNetwork(torso=torso, num_actions=num_actions, obs_ndim=len(obs_shape))

    def use_joint_forward() -> bool:
        """``joint_forward``, or where None its rule (inside ``learn``: the vmap's width)."""
        if joint_forward is not None:
            return joint_forward
        return axis_name is not None and execution.joint_forward_for(runs())

    def layers_to_fuse(batch_size: int) -> dict[fused_layers.Path, int]:
        """The layers whose RMSprop step is `dense_rmsprop`'s: path -> width."""
        if not fused_rmsprop:
            return {}
        return {
            path: fan_out
            for path, (fan_in, fan_out) in torso_layers.items()
            if dense_rmsprop.supports(batch_size, fan_in, fan_out, rmsprop_kernel)
        }

    def runs() -> int:
        """The width of the vmap over runs ``learn`` is traced in (1 without one)."""
        return 1 if axis_name is None else jax.lax.axis_size(axis_name)

    def kernel_of(batch_size: int) -> fused_dqn.Kernel:
        """``fused_update``'s kernel: ``update_kernel``, or where auto its rule at this width."""
        if not isinstance(update_kernel, str):
            return update_kernel
        name = update_kernel
        if name == "auto":
            fitting = kernels_fitting(obs_shape, num_actions, torso, batch_size)
            name = execution.update_kernel_for(runs(), fitting)
        return KERNELS[name]

    def use_fused_update(batch_size: int) -> bool:
        """``fused_update``; raises where the network does not fit its kernel."""
        kernel = kernel_of(batch_size)
        supported = fused_dqn.supports(math.prod(obs_shape), torso, num_actions, batch_size, kernel)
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
            kernel=kernel_of(batch.action.shape[0]),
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
        width = max(fused.values())
        if (
            fused_input_grad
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
                rmsprop_kernel,
            )
            return loss_aux, grads, {path: step}
        batch_size = batch.action.shape[0]
        kernel = rmsprop_kernel
        ordered = rmsprop_after_backward and kernel.in_place and kernel.grad_by != "xla"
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
        """``act_ahead`` (with the fused update)."""
        return act_ahead and use_fused_update(batch_size)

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
