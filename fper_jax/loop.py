"""The generic off-policy training loop, compiled end to end with ``lax.scan``.

One step: act, step the env, add the transition, sample, learn, update priorities. Every
``eval_every`` steps: the mean return of ``eval_episodes`` greedy episodes. A run is a pure
function of (key, HParams), so ``jax.vmap`` over a stack of both runs a whole sweep of
seeds × mu × variants in one program; at a run width W >= 1 (`make_sweep`,
`fper_jax.sharding`) run i of a sweep equals the same run alone, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh

from fper_jax import envs, execution, replay, sharding
from fper_jax.agents import ddpg, dueling_dqn, td3
from fper_jax.agents.base import Agent, Transition
from fper_jax.config import RunSpec, TrainConfig, sweep_specs  # noqa: F401 (re-exported)
from fper_jax.envs.base import step_reset_where_done
from fper_jax.execution import Execution
from fper_jax.hparams import HParams, sweep_inputs  # noqa: F401 (re-exported)


@struct.dataclass
class TrainState:
    """Everything that changes during one run."""

    agent: Any  # the agent's state (params, targets, optimizer states, update counter)
    replay: replay.ReplayState
    env_state: Any  # the training env's state
    obs: jax.Array  # [*obs_shape] float32, observation to act on
    key: jax.Array  # PRNG key of the run
    step: jax.Array  # [] int32, env steps taken
    episode_return: jax.Array  # [] float32, return of the current training episode so far


class Metrics(NamedTuple):
    """One row per evaluation ([n_evals] leading axis from ``run``)."""

    step: jax.Array  # [] int32, env steps at the evaluation
    eval_return: jax.Array  # [] float32, mean return of the greedy evaluation episodes
    train_return: (
        jax.Array
    )  # [] float32, mean return of training episodes ended since the last row (nan if none)
    loss: jax.Array  # [] float32, mean critic loss of the block's updates (nan if none)
    finite: jax.Array  # [] bool, loss and parameters are finite
    buffer_age: jax.Array  # [] float32, mean age (env steps since insertion) of the filled slots
    sampled_age: jax.Array  # [] float32, mean age of the block's replayed transitions (nan: none)
    newest_mass: jax.Array  # [] float32, sampling mass on the newest 10% of filled slots
    sampled_count: jax.Array  # [] float32, mean replay count C of the replayed transitions
    nonfinite_td: jax.Array  # [] int32, non-finite |δ| the buffer has ignored so far


def resolve_execution(
    config: TrainConfig,
    spec: envs.EnvSpec,
    axis_name: str | None,
    runs: int | None = None,
    short_step: bool = False,
) -> Execution:
    """``config.execution`` with its ``auto`` / ``null`` fields chosen (`execution.resolve`)
    for an env of ``spec`` (``short_step``: stepped on the device with a cheap reset), the
    backend and the runs a device vmaps (``runs``; 1 without ``axis_name``; None: not known,
    see `Execution.resolved`)."""
    dqn = config.agent == "dueling_dqn" and spec.is_discrete
    fitting = (
        dueling_dqn.kernels_fitting(
            spec.obs_shape, spec.num_actions, config.hidden, config.batch_size
        )
        if dqn
        else ()
    )
    facts = execution.Facts(
        backend=jax.default_backend(),
        runs=1 if axis_name is None else runs,
        vmapped=axis_name is not None,
        dqn=dqn,
        optimizer=config.optimizer,
        replay_kernels=config.replay_kernels,
        batch_size=config.batch_size,
        kernels_fitting=fitting,
        short_step=short_step,
    )
    return execution.resolve(config.execution, facts)


def plan_execution(config: TrainConfig, n_runs: int, n_devices: int) -> Execution:
    """`resolve_execution` before the env or any program exists: for a sweep of ``n_runs``
    runs over ``n_devices`` devices (`execution.runs_per_device`), the env described by
    `envs.describe`. The command line records its result and builds the sweep with it."""
    spec, short_step = envs.describe(config.env)
    width = sharding.resolve_run_width(config.run_width, spec is not None and not short_step)
    n_padded = -(-n_runs // n_devices) * n_devices
    runs = execution.runs_per_device(width, n_padded, n_devices)
    axis = None if width == 1 else sharding.BATCH_AXIS
    if spec is None:  # a brax env: continuous actions, no choice depends on its shapes
        spec = envs.EnvSpec(config.env, (1,), None, (1,), -1.0, 1.0, 1)
    return resolve_execution(config, spec, axis, runs, short_step)


def make_agent(
    config: TrainConfig,
    spec: envs.EnvSpec,
    axis_name: str | None = None,
    how: Execution | None = None,
) -> Agent:
    """The agent ``config.agent`` for an env of ``spec``; ``axis_name``: the ``vmap`` over runs
    its ``learn`` runs under, if any (DQN's target copy then branches, see `make_train`);
    ``how``: a resolved `Execution` (default: `resolve_execution`'s, the vmap's width not
    known)."""
    how = resolve_execution(config, spec, axis_name) if how is None else how
    if config.agent == "dueling_dqn":
        if not spec.is_discrete:
            raise ValueError(f"dueling_dqn needs a discrete env; {spec.name} is continuous")
        return dueling_dqn.make_agent(
            spec.obs_shape,
            spec.num_actions,
            torso=config.hidden,
            target_period=config.target_period,
            eps_decay_steps=config.eps_decay_steps,
            optimizer=config.optimizer,
            huber_delta=config.huber_delta,
            axis_name=axis_name,
            joint_forward=how.joint_forward,
            fused_rmsprop=how.fused_rmsprop,
            fused_input_grad=how.fused_input_grad,
            fused_update=how.update == "fused",
            update_kernel=how.update_kernel,
            act_ahead=bool(how.act_ahead),
        )
    if spec.is_discrete:
        raise ValueError(f"{config.agent} needs a continuous env; {spec.name} is discrete")
    common = dict(
        obs_shape=spec.obs_shape,
        action_dim=spec.action_shape[0],
        action_low=spec.action_low,
        action_high=spec.action_high,
        hidden=config.hidden,
        random_steps=config.random_steps,
        optimizer=config.optimizer,
        huber_delta=config.huber_delta,
    )
    if config.agent == "ddpg":
        return ddpg.make_agent(**common)
    return td3.make_agent(**common, policy_delay=config.policy_delay)


def importance_exponent(hp: HParams, step: jax.Array, total_steps: int) -> jax.Array:
    """beta of Eq. (11) at env step ``step``: annealed linearly from ``hp.beta0`` to 1 over
    ``total_steps`` (or held at ``hp.beta0`` where ``hp.anneal_beta`` is False), [] float32."""
    progress = jnp.minimum(step.astype(jnp.float32) / total_steps, 1.0)
    return hp.beta0 + (1.0 - hp.beta0) * jnp.where(hp.anneal_beta, progress, 0.0)


def _example_transition(spec: envs.EnvSpec) -> Transition:
    obs = jnp.zeros(spec.obs_shape, jnp.float32)
    if spec.is_discrete:
        action = jnp.zeros((), jnp.int32)
    else:
        action = jnp.zeros(spec.action_shape, jnp.float32)
    return Transition(obs, action, jnp.zeros(()), jnp.zeros((), bool), obs)


class TrainParts(NamedTuple):
    """The pure functions of one training run (unbatched; `make_train_parts`)."""

    init: Callable  # (key, hp) -> TrainState
    run: Callable  # (ts, hp, n_steps, clock=None) -> (TrainState, Metrics [n_evals])
    # (ts, hp, clock) -> ((TrainState, clock), Metrics row with eval_return NaN, EvalInputs):
    # ``eval_every`` training steps, the part of ``run`` between two evaluations
    train_block: Callable
    evaluate: Callable  # (agent_state, hp, key, step) -> [] float32 mean greedy return
    # train_block's halves: (ts, hp, clock, n_steps) -> ((TrainState, clock), step outputs
    # [n_steps]) and (ts, hp, step outputs [eval_every]) -> (TrainState, row, EvalInputs)
    train_steps: Callable
    finish_block: Callable
    execution: Execution  # how the steps are computed (`resolve_execution`'s)


class EvalInputs(NamedTuple):
    """What one evaluation needs from the training block before it (`TrainParts`)."""

    agent: Any  # a copy of the agent state (the block's TrainState may be donated)
    key: jax.Array  # the evaluation's PRNG key
    step: jax.Array  # [] int32, env steps at the evaluation


def make_train(
    config: TrainConfig,
    env: envs.Env | None = None,
    eval_env: envs.Env | None = None,
    axis_name: str | None = None,
) -> tuple[Callable, Callable]:
    """Builds the pure ``init`` and ``run`` functions of one training run.

    See `make_train_parts`, which also returns ``run``'s two halves, a training block and an
    evaluation, as separate functions.
    """
    parts = make_train_parts(config, env, eval_env, axis_name)
    return parts.init, parts.run


def make_train_parts(
    config: TrainConfig,
    env: envs.Env | None = None,
    eval_env: envs.Env | None = None,
    axis_name: str | None = None,
    runs: int | None = None,
) -> TrainParts:
    """Builds the pure functions of one training run.

    Args:
      config: static setting (validated here, before anything is traced).
      env: training env (default ``envs.make(config.env)``).
      eval_env: evaluation env (default: ``env`` itself, or for a bridged env a second
        ``envs.make(config.env)`` with its own host pool).
      axis_name: the name of the ``vmap`` over runs that ``run`` will be called under, if any.
        An env with ``step_no_reset`` (MJX) then resets only on steps where some run's
        episode ended (`envs.base.step_reset_where_done`).
      runs: the width of that vmap, where known: ``config.execution``'s choices that depend on
        it are then made here (`resolve_execution`), else in the trace.

    Returns:
      `TrainParts`: ``init(key, hp) -> TrainState`` and ``run(train_state, hp, n_steps) ->
      (TrainState, Metrics)``, where ``n_steps`` is static and a multiple of
      ``config.eval_every`` and ``Metrics`` has one row per evaluation; ``run`` is
      ``train_block`` then ``evaluate``, once per evaluation, in one ``lax.scan``. All are
      unbatched; ``jax.vmap`` them over runs.
    """

    def make_env() -> envs.Env:
        return envs.make(
            config.env, config.host_workers, config.mjx_ls_iterations, config.mjx_iterations
        )

    env = make_env() if env is None else env
    if eval_env is None:  # pure envs are shared; a bridged env needs a host pool of its own
        eval_env = make_env() if env.host_stepped else env
    spec = env.spec
    short_step = not env.host_stepped and env.step_no_reset is None
    how = resolve_execution(config, spec, axis_name, runs, short_step)
    agent = make_agent(config, spec, axis_name, how)
    example = _example_transition(spec)

    def init(key: jax.Array, hp: HParams) -> TrainState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        env_state, obs = env.reset(k_env)
        return TrainState(
            agent=agent.init(k_agent, obs, hp.agent),
            replay=replay.init(
                config.capacity, example, kernels=config.replay_kernels, warps=how.replay_warps
            ),
            env_state=env_state,
            obs=obs,
            key=k_run,
            step=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((), jnp.float32),
        )

    def no_learn(agent_state, batch, weights, hp):
        """``agent.learn``'s outputs where no update runs: the state, zero δ and metrics."""
        metrics = jax.eval_shape(agent.learn, agent_state, batch, weights, hp)[2]
        zeros = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), metrics)
        return agent_state, jnp.zeros_like(weights), zeros

    def learn_or_skip(learning, agent_state, batch, hp):
        return jax.lax.cond(
            learning, agent.learn, no_learn, agent_state, batch.items, batch.weights, hp
        )

    def learn_ahead_or_skip(learning, agent_state, batch, hp, next_obs):
        """`learn_or_skip` with the agent's `Lookahead`: also Q(next_obs, ·) of the state
        returned (the update's, or where none ran a forward)."""
        lookahead = agent.lookahead

        def skip(agent_state, batch, weights, hp, next_obs):
            state, td, metrics = no_learn(agent_state, batch, weights, hp)
            return state, td, metrics, lookahead.values(agent_state, next_obs)

        args = (agent_state, batch.items, batch.weights, hp, next_obs)
        return jax.lax.cond(learning, lookahead.learn, skip, *args)

    def uses_lookahead() -> bool:
        """Whether the steps carry the agent's values of the next observation (traced where
        ``learn`` is: inside the vmap over runs)."""
        return agent.lookahead is not None and agent.lookahead.used(config.batch_size)

    def replays_ahead() -> bool:
        """Whether the steps carry their priority update to the next step's replay kernel."""
        return bool(how.replay_ahead)

    def train_step(ts: TrainState, hp: HParams, clock: jax.Array, values=None, pending=None):
        """One step; ``values``: None, or with `uses_lookahead` the agent's values of
        ``ts.obs`` (returned for the next step's, as the third output). ``pending``: None, or
        with `replays_ahead` the last step's update not yet run (indices, td, apply), run here
        with this step's add and sample; this step's is returned as the fourth output."""
        key, k_act, k_env, k_sample = jax.random.split(ts.key, 4)
        if values is None:
            action = agent.act(ts.agent, ts.obs, k_act, ts.step, hp.agent, explore=True)
        else:
            action = agent.lookahead.act(values, k_act, ts.step, hp.agent, explore=True)
        if not spec.is_discrete:
            action = jnp.where(jnp.isfinite(action), action, 0.0)  # a diverged run's NaNs
        if env.step_no_reset is None:
            env_state, timestep = env.step(ts.env_state, action, k_env)
        else:
            env_state, timestep = step_reset_where_done(env, ts.env_state, action, k_env, axis_name)
        transition = Transition(
            ts.obs, action, timestep.reward, timestep.terminated, timestep.final_obs
        )
        beta = importance_exponent(hp, ts.step, config.total_steps)
        if pending is None:
            buffer, batch = replay.add_and_sample(
                ts.replay, transition, k_sample, config.batch_size, hp.replay, beta
            )
        else:
            indices, td, apply = pending
            buffer, batch = replay.update_add_and_sample(
                ts.replay,
                indices,
                td,
                transition,
                k_sample,
                config.batch_size,
                hp.replay,
                beta,
                apply=apply,
            )
        learning = clock + 1 >= config.learning_starts
        if values is None:
            agent_state, td, info = learn_or_skip(learning, ts.agent, batch, hp.agent)
        else:
            agent_state, td, info, values = learn_ahead_or_skip(
                learning, ts.agent, batch, hp.agent, timestep.obs
            )
        if pending is None:
            buffer = replay.update(buffer, batch.indices, td, hp.replay, apply=learning)
            # read from the updated state: reading the pre-update one would copy the buffer
            sampled_age, sampled_count = replay.sampled_freshness(buffer, batch.indices)
        else:  # the update runs in the next step's kernel (or at the end of the call)
            sampled_age, sampled_count = replay.sampled_freshness_after_update(
                buffer, batch.indices, td, learning
            )
            pending = (batch.indices, td, learning)
        done = timestep.terminated | timestep.truncated
        episode_return = ts.episode_return + timestep.reward
        ts = ts.replace(
            agent=agent_state,
            replay=buffer,
            env_state=env_state,
            obs=timestep.obs,
            key=key,
            step=ts.step + 1,
            episode_return=jnp.where(done, 0.0, episode_return),
        )
        ended_return = jnp.where(done, episode_return, 0.0)
        outputs = (done, ended_return, learning, info["loss/critic"], sampled_age, sampled_count)
        return ts, outputs, values, pending

    def evaluate(agent_state, hp: HParams, key: jax.Array, step: jax.Array) -> jax.Array:
        """Mean return of ``eval_episodes`` greedy episodes, each up to the env's limit."""
        n = config.eval_episodes
        k_reset, k_loop = jax.random.split(key)
        env_states, obs = jax.vmap(eval_env.reset)(jax.random.split(k_reset, n))

        def body(carry):
            t, env_states, obs, done, returns, key = carry
            key, k_act, k_step = jax.random.split(key, 3)
            actions = agent.act(agent_state, obs, k_act, step, hp.agent, explore=False)
            if eval_env.step_no_reset is None:
                env_states, ts = jax.vmap(eval_env.step)(
                    env_states, actions, jax.random.split(k_step, n)
                )
            else:  # one episode per env: nothing to reset
                env_states, ts = jax.vmap(eval_env.step_no_reset)(env_states, actions)
            returns = returns + jnp.where(done, 0.0, ts.reward)
            done = done | ts.terminated | ts.truncated
            return t + 1, env_states, ts.obs, done, returns, key

        def not_finished(carry):
            t, _, _, done, _, _ = carry
            if eval_env.host_stepped:  # under vmap a done-dependent stop would freeze some rows
                return t < spec.max_episode_steps
            return (t < spec.max_episode_steps) & ~jnp.all(done)

        carry = (
            jnp.zeros((), jnp.int32),
            env_states,
            obs,
            jnp.zeros(n, bool),
            jnp.zeros(n),
            k_loop,
        )
        returns = jax.lax.while_loop(not_finished, body, carry)[4]
        return jnp.mean(returns)

    def train_steps(ts: TrainState, hp: HParams, clock: jax.Array, n_steps: int):
        """``n_steps`` training steps: ((ts, clock), per-step outputs, each [n_steps]). With
        the agent's `Lookahead` (`uses_lookahead`) each step acts on the values the previous
        step's ``learn`` gave for its observation (the first on a forward). With
        `replays_ahead` each step's priority update runs in the next step's replay kernel (the
        first's is empty: apply False) and the last one after the scan."""

        def step(carry, _):
            ts, clock, values, pending = carry
            ts, out, values, pending = train_step(ts, hp, clock, values, pending)
            return (ts, clock + 1, values, pending), out

        values = agent.lookahead.values(ts.agent, ts.obs) if uses_lookahead() else None
        pending = None
        if replays_ahead():
            batch = config.batch_size
            pending = (
                jnp.zeros(batch, jnp.int32),
                jnp.zeros(batch, jnp.float32),
                jnp.asarray(False),
            )
        carry = (ts, clock, values, pending)
        (ts, clock, _, pending), outputs = jax.lax.scan(
            step, carry, None, length=n_steps, unroll=how.scan_unroll
        )
        if pending is not None:
            indices, td, apply = pending
            ts = ts.replace(replay=replay.update(ts.replay, indices, td, hp.replay, apply=apply))
        return (ts, clock), outputs

    def train_block(ts: TrainState, hp: HParams, clock: jax.Array):
        """``eval_every`` training steps and the metrics row without its evaluation."""
        (ts, clock), outputs = train_steps(ts, hp, clock, config.eval_every)
        ts, row, eval_inputs = finish_block(ts, hp, outputs)
        return (ts, clock), row, eval_inputs

    def finish_block(ts: TrainState, hp: HParams, outputs):
        """The block's metrics row (eval_return NaN) from its steps' outputs [eval_every]."""
        done, ended_return, learning, loss, sampled_age, sampled_count = outputs
        key, k_eval = jax.random.split(ts.key)
        ts = ts.replace(key=key)
        n_ended = jnp.sum(done)
        n_learning = jnp.sum(learning)
        params_finite = jnp.all(
            jnp.stack(
                [
                    jnp.all(jnp.isfinite(x))
                    for x in jax.tree.leaves(ts.agent)
                    if jnp.issubdtype(x.dtype, jnp.floating)
                ]
            )
        )

        def mean_over_updates(x):
            total = jnp.sum(jnp.where(learning, x, 0.0))
            return jnp.where(n_learning > 0, total / jnp.maximum(n_learning, 1), jnp.nan)

        mean_loss = mean_over_updates(loss)
        fresh = replay.freshness(ts.replay, hp.replay)
        row = Metrics(
            step=ts.step,
            eval_return=jnp.full((), jnp.nan, jnp.float32),  # filled in by `evaluate`
            train_return=jnp.where(
                n_ended > 0, jnp.sum(ended_return) / jnp.maximum(n_ended, 1), jnp.nan
            ),
            loss=mean_loss,
            finite=params_finite & (jnp.isfinite(mean_loss) | (n_learning == 0)),
            buffer_age=fresh.mean_age,
            sampled_age=mean_over_updates(sampled_age),
            newest_mass=fresh.newest_share,
            sampled_count=mean_over_updates(sampled_count),
            nonfinite_td=ts.replay.nonfinite_td,
        )
        eval_inputs = EvalInputs(jax.tree.map(jnp.copy, ts.agent), k_eval, ts.step)
        return ts, row, eval_inputs

    def block(ts: TrainState, hp: HParams, clock: jax.Array):
        (ts, clock), row, eval_inputs = train_block(ts, hp, clock)  # its agent copy is unused
        eval_return = evaluate(ts.agent, hp, eval_inputs.key, eval_inputs.step)
        return (ts, clock), row._replace(eval_return=eval_return)

    def run(
        ts: TrainState, hp: HParams, n_steps: int, clock: jax.Array | None = None
    ) -> tuple[TrainState, Metrics]:
        """``clock``: the env step that decides when learning starts, default ``ts.step``.

        A sweep passes one unbatched clock for all its runs (they step in lockstep), so under
        ``vmap`` the learn-or-skip ``lax.cond`` stays a branch instead of becoming a select
        that computes the update and copies the agent state at every warm-up step.
        """
        if n_steps % config.eval_every:
            raise ValueError(
                f"n_steps={n_steps} must be a multiple of eval_every={config.eval_every}"
            )
        clock = ts.step if clock is None else clock
        (ts, _), rows = jax.lax.scan(
            lambda carry, _: block(carry[0], hp, carry[1]),
            (ts, clock),
            None,
            length=n_steps // config.eval_every,
        )
        return ts, rows

    return TrainParts(init, run, train_block, evaluate, train_steps, finish_block, how)


class SweepParts(NamedTuple):
    """A sweep's compiled programs (`make_sweep_parts`); every argument and output carries a
    leading runs axis [R]."""

    init: Callable  # (keys [R], hps [R]) -> TrainState [R]
    run: Callable  # (states [R], hps [R], n_steps) -> (TrainState [R], Metrics [R, n_evals])
    # (states [R], hps [R]) -> (TrainState [R], Metrics [R] with eval_return NaN, EvalInputs [R])
    train_block: Callable
    evaluate: Callable  # (eval_inputs [R], hps [R]) -> [R] float32 eval_return
    # (states [R], hps [R], n_steps) -> (TrainState [R], step outputs [R, n_steps]); donates
    train_steps: Callable
    # (states [R], hps [R], step outputs: a tuple of pieces [R, n] making up eval_every steps)
    # -> (TrainState [R], Metrics [R], EvalInputs [R]); train_block is train_steps then this
    finish_block: Callable
    execution: Execution  # how the steps are computed (`resolve_execution`'s)


def make_sweep(
    config: TrainConfig, mesh: Mesh | None = None, **env_kwargs
) -> tuple[Callable, Callable]:
    """``jax.jit`` of ``init`` and ``run`` over a leading runs axis, at ``config.run_width``.

    With run width W >= 1 (default on CPU: 1) each device maps its runs in groups of W
    (`sharding.map_runs`), so run i of any sweep equals the same run alone, on any device
    count; W = 0 (default elsewhere) vmaps all of a device's runs together, and a run's floats
    then depend on how many runs share its device.

    Args:
      config: the static setting.
      mesh: optional 1-D ``"runs"`` mesh (``sharding.runs_mesh``): inputs and outputs are then
        sharded over its devices along the runs axis, whose length must be a multiple of the
        mesh size (``sharding.pad_runs``). Nothing is gathered between chunks.
      **env_kwargs: ``env`` / ``eval_env`` for ``make_train``.

    Returns:
      ``init(keys [R], hps [R]) -> TrainState [R]`` and ``run(states [R], hps [R], n_steps)
      -> (TrainState [R], Metrics [R, n_evals])`` (n_steps static; states are donated).
    """
    parts = make_sweep_parts(config, mesh, **env_kwargs)
    return parts.init, parts.run


def make_sweep_parts(
    config: TrainConfig, mesh: Mesh | None = None, n_runs: int | None = None, **env_kwargs
) -> SweepParts:
    """`make_sweep`'s ``init`` and ``run``, and ``run``'s halves as programs of their own.

    ``n_runs``: the sweep's runs (a multiple of the mesh's size), where known: at run width 0
    the choices of ``config.execution`` that depend on a device's share are then made here
    and returned resolved (``SweepParts.execution``), else in the trace.

    ``train_block`` (``eval_every`` steps of every run; states donated) and ``evaluate`` (the
    greedy evaluation after it) compile separately, so they can compile in parallel and the
    host can show training progress before the evaluation is done. Calling ``train_block``
    and then ``evaluate`` on its `EvalInputs` gives the rows of ``run``, bit for bit on CPU.
    """
    given = [e for e in env_kwargs.values() if e is not None]
    host_stepped = (
        any(e.host_stepped for e in given)
        if given
        else envs.ALIASES.get(config.env, config.env).startswith(envs.GYM_PREFIX)
    )
    width = sharding.resolve_run_width(config.run_width, host_stepped)
    axis = None if width == 1 else sharding.BATCH_AXIS  # W = 1 runs unbatched: no vmap
    n_devices = 1 if mesh is None else mesh.size
    runs = execution.runs_per_device(width, n_runs, n_devices)
    parts = make_train_parts(config, axis_name=axis, runs=runs, **env_kwargs)

    def sweep_init(keys: jax.Array, hps: HParams) -> TrainState:
        return sharding.map_runs(parts.init, width, keys, hps, axis_name=axis)

    def sweep_run(states: TrainState, hps: HParams, n_steps: int):
        clock = states.step[0]  # runs of a sweep step in lockstep

        def one_run(ts: TrainState, hp: HParams):
            return parts.run(ts, hp, n_steps, clock)

        return sharding.map_runs(one_run, width, states, hps, axis_name=axis)

    def sweep_train_block(states: TrainState, hps: HParams):
        clock = states.step[0]

        def one_run(ts: TrainState, hp: HParams):
            (ts, _), row, eval_inputs = parts.train_block(ts, hp, clock)
            return ts, row, eval_inputs

        return sharding.map_runs(one_run, width, states, hps, axis_name=axis)

    def sweep_train_steps(states: TrainState, hps: HParams, n_steps: int):
        clock = states.step[0]

        def one_run(ts: TrainState, hp: HParams):
            (ts, _), outputs = parts.train_steps(ts, hp, clock, n_steps)
            return ts, outputs

        return sharding.map_runs(one_run, width, states, hps, axis_name=axis)

    def sweep_finish_block(states: TrainState, hps: HParams, pieces: tuple):
        outputs = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1), *pieces)
        return sharding.map_runs(parts.finish_block, width, states, hps, outputs, axis_name=axis)

    def sweep_evaluate(eval_inputs: EvalInputs, hps: HParams) -> jax.Array:
        def one_run(inputs: EvalInputs, hp: HParams):
            return parts.evaluate(inputs.agent, hp, inputs.key, inputs.step)

        return sharding.map_runs(one_run, width, eval_inputs, hps, axis_name=axis)

    return SweepParts(
        init=sharding.jit_runs(sweep_init, width, mesh),
        run=sharding.jit_runs(sweep_run, width, mesh, static_argnums=2, donate_argnums=0),
        train_block=sharding.jit_runs(sweep_train_block, width, mesh, donate_argnums=0),
        evaluate=sharding.jit_runs(sweep_evaluate, width, mesh),
        train_steps=sharding.jit_runs(
            sweep_train_steps, width, mesh, static_argnums=2, donate_argnums=0
        ),
        finish_block=sharding.jit_runs(sweep_finish_block, width, mesh, donate_argnums=0),
        execution=parts.execution,
    )
