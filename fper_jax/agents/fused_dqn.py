"""The Dueling DQN's whole update in one Pallas kernel, or three (issue 22: at one run the
update is ~40 small XLA kernels, each a launch; at many runs it reads the weights several times
over).

One program per run does what `dueling_dqn`'s ``learn`` does with optax, for the network
obs [B, D] -> ReLU Dense(H1) -> ReLU Dense(H2) -> value Dense(1) and advantage Dense(A),
Eq. (4), RMSprop (`base.make_optimizer("rmsprop")`):

1. forwards: the online net on s_{t-1}, the target net on s_t, and the online net on s_t where
   the run is Double DQN (a branch in the kernel), in one loop over H1 in chunks of C: a
   chunk of the first layer (D products per unit, no dot) feeds the second layer's dot, so
   the hidden layer [B, H1] is never stored, and a chunk of the online W2 is read once for
   both its forwards;
2. δ of Eq. (8) (argmax by the target or, with ``double``, the online net; first index on
   ties), the IS-weighted loss ½ δ² or Huber, and its gradient at Q(s_{t-1}, a_{t-1});
3. the backward through the heads and the second torso layer's ReLU, then per chunk, from
   the old weights: the first layer's chunk again, dW2's chunk hᵀ dz2 and dh1 = dz2 W2ᵀ, and
   RMSprop's step of that chunk of W2, W1 and b1 in place; last the heads' and b2's steps.

The gradient and the hidden activations never go to memory: a run's update reads W2 (96% of
the paper's weights) twice (the forwards and the backward; L2-resident at one run), the
target's once, ν once, and writes the weights and ν once; the small first layer and the batch
are read again where used (from cache). The backward loads every old weight and ν of a chunk
before a barrier and stores the new ones after it, so the in-place writes never race a read.

``Kernel(split=True)`` (`DEFAULT_KERNEL`, `NARROW_KERNEL`) makes it three kernels a run, with
more programs: the forwards over S programs (each summing over H1 / S units), the heads, δ
and loss (one program, which writes dL/dz2 [B, H2]), and step 3's torso part over H1 / C
programs, one per chunk (a chunk's backward and RMSprop need only its own rows, given dL/dz2).

The products round apart from XLA's (Triton's dot may use TF32, as XLA's may; sums go in
another order), so results equal optax's within float rounding. In Pallas' interpreter (the
CPU) the products are XLA's.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from fper_jax.agents.dense_rmsprop import DECAY, EPS, power_of_two, rmsprop_update
from fper_jax.agents.networks import dueling_aggregation

CHUNK = 32
"""Units of the first torso layer per step of the torso's loop (32 was the fastest of 16, 32
and 64 for the paper's network at 1,024 runs on an H200: experiments/benchmarks/RESULTS.md)."""
MAX_OBS = 32
"""The widest flattened observation: the first layer is D products per unit, unrolled."""
MAX_ACTIONS = 16
MAX_TILE = 64 * 128
"""The most values of a [C, H2] chunk of W2 and of the [B, H2] layer a program holds: the
paper's network's (chunk 64, batch 32, H2 128). Larger tiles would want more registers and
shared memory per program than Triton may give; not compiled yet."""


@dataclasses.dataclass(frozen=True)
class Kernel:
    """How the update is compiled (static).

    Attributes:
      chunk: units of H1 per step of the torso's loop (a power of two >= 16 dividing H1).
      num_warps: Triton's warps for a run's program.
      num_stages: Triton's software-pipelining stages of the loops.
      in_place: the weights and ν aliased to the new ones (XLA copies them first where it
        must keep the old ones).
      branch: Double DQN's forward on s_t in a branch that only Double DQN runs take; False:
        computed for every run and picked by a select (no control flow in the kernel).
      split: three kernels instead of one: the forwards (``forward_programs`` programs a
        run, each summing over H1 / S units), the heads, δ and loss (one program a run; it
        writes dL/dz2 [B, H2]), and the torso's backward and RMSprop (H1 / C programs a run,
        one per chunk). More programs for few runs; dL/dz2 and the sums go to memory.
      forward_programs: S, with ``split`` (a power of two dividing H1 / C).
    """

    chunk: int = CHUNK
    num_warps: int = 4
    num_stages: int = 1
    in_place: bool = True
    branch: bool = True
    split: bool = False
    forward_programs: int = 1

    def __post_init__(self):
        if not power_of_two(self.chunk):
            raise ValueError(f"Kernel.chunk must be a power of two >= 16; got {self.chunk}")
        if self.num_warps < 1 or self.num_stages < 1:
            raise ValueError(
                f"Kernel.num_warps and num_stages must be >= 1; got {self.num_warps}, "
                f"{self.num_stages}"
            )
        programs = self.forward_programs
        if programs < 1 or programs & (programs - 1) or (programs > 1 and not self.split):
            raise ValueError(
                "Kernel.forward_programs must be a power of two, and 1 without split; got "
                f"{programs} (split {self.split})"
            )


DEFAULT_KERNEL = Kernel(split=True, num_stages=3)
"""`update`'s kernel: split in three, one forward program a run, its loop over the chunks
pipelined in three stages. Of the kernels measured at 16 and 1,024 runs, the fastest
(experiments/benchmarks/RESULTS.md)."""
NARROW_KERNEL = Kernel(split=True, num_stages=3, forward_programs=4)
"""The kernel for few runs: `DEFAULT_KERNEL` with the forwards over four programs a run, a
shorter chain where runs do not fill the card (the fastest measured at 1 to 8 runs)."""


class Layers(NamedTuple):
    """The network's parameters (or their ν) in the kernel's order, flax's shapes."""

    w1: Any  # [D, H1]
    b1: Any  # [H1]
    w2: Any  # [H1, H2]
    b2: Any  # [H2]
    wv: Any  # [H2, 1]
    bv: Any  # [1]
    wa: Any  # [H2, A]
    ba: Any  # [A]


def layers(tree: Any) -> Layers:
    """`Layers` of a `networks.DuelingQNetwork`'s variables (or a like tree, e.g. ν)."""
    p = tree["params"]
    torso = p["MLP_0"]
    return Layers(
        torso["Dense_0"]["kernel"],
        torso["Dense_0"]["bias"],
        torso["Dense_1"]["kernel"],
        torso["Dense_1"]["bias"],
        p["value"]["kernel"],
        p["value"]["bias"],
        p["advantage"]["kernel"],
        p["advantage"]["bias"],
    )


def variables(lay: Layers) -> dict:
    """The inverse of `layers`: a DuelingQNetwork's variables tree."""
    return {
        "params": {
            "MLP_0": {
                "Dense_0": {"bias": lay.b1, "kernel": lay.w1},
                "Dense_1": {"bias": lay.b2, "kernel": lay.w2},
            },
            "advantage": {"bias": lay.ba, "kernel": lay.wa},
            "value": {"bias": lay.bv, "kernel": lay.wv},
        }
    }


def requirements(kernel: Kernel = DEFAULT_KERNEL) -> str:
    """What `supports` asks of the network and batch, for error messages."""
    return (
        f"two torso layers (H1 a multiple of {kernel.chunk * kernel.forward_programs}, H2 a "
        "power of two >= 16), a "
        f"power-of-two batch >= 16, observations of at most {MAX_OBS} values, 2 to "
        f"{MAX_ACTIONS} actions and H2 x max(chunk, batch) <= {MAX_TILE}"
    )


def supports(
    obs_dim: int,
    torso: tuple[int, ...],
    num_actions: int,
    batch: int,
    kernel: Kernel = DEFAULT_KERNEL,
) -> bool:
    """Whether `update` takes this network and batch: two torso layers, H1 a multiple of the
    chunk, H2 and B powers of two >= 16 (Triton's dot), D <= `MAX_OBS`, A <= `MAX_ACTIONS`,
    chunk x H2 and B x H2 at most `MAX_TILE`."""
    if len(torso) != 2:
        return False
    h1, h2 = torso
    return (
        h1 % kernel.chunk == 0
        and power_of_two(h2)
        and power_of_two(batch)
        and 1 <= obs_dim <= MAX_OBS
        and 2 <= num_actions <= MAX_ACTIONS
        and max(kernel.chunk, batch) * h2 <= MAX_TILE
        and (h1 // kernel.chunk) % kernel.forward_programs == 0
    )


def _dot(a, b, contract):
    return jax.lax.dot_general(a, b, (contract, ((), ())))


def _first_rows(p: Layers, k, chunk: int, obs_dim: int):
    """(W1's rows [C] each, b1 [C]) of units [kC, (k+1)C)."""
    cols = pl.ds(k * chunk, chunk)
    return [p.w1[i, cols] for i in range(obs_dim)], p.b1[cols]


def _first_layer(x_ref, rows):
    """z1 [B, C] of a chunk's (W1 rows, b1): D products per unit."""
    w1, b1 = rows
    z = x_ref[:, 0][:, None] * w1[0][None, :]
    for i in range(1, len(w1)):
        z = z + x_ref[:, i][:, None] * w1[i][None, :]
    return z + b1[None, :]


def _forward_sums(obs_ref, next_obs_ref, online, target, double, count, kernel, first=None):
    """Σ over ``count`` chunks from ``first`` (a traced chunk index; None: from 0) of h1 W2,
    [B, H2] each: the online net's on s_{t-1}, the target's on s_t, and (Double DQN runs;
    zeros for the others with ``kernel.branch``) the online net's on s_t. One read of a chunk
    of the online W2 serves both its forwards. The loop's trip count is static."""
    chunk, obs_dim = kernel.chunk, obs_ref.shape[1]

    def layer(x_ref, first, w):
        return _dot(jnp.maximum(_first_layer(x_ref, first), 0.0), w, ((1,), (0,)))

    def forward(j, acc):
        k = j if first is None else first + j
        rows = pl.ds(k * chunk, chunk)
        w2 = online.w2[rows, :]
        on_tm1, tgt_t, on_t = acc
        online_rows = _first_rows(online, k, chunk, obs_dim)
        target_rows = _first_rows(target, k, chunk, obs_dim)
        if kernel.branch:
            on_t = jax.lax.cond(
                double, lambda: on_t + layer(next_obs_ref, online_rows, w2), lambda: on_t
            )
        else:
            on_t = on_t + layer(next_obs_ref, online_rows, w2)
        return (
            on_tm1 + layer(obs_ref, online_rows, w2),
            tgt_t + layer(next_obs_ref, target_rows, target.w2[rows, :]),
            on_t,
        )

    zeros = jnp.zeros((obs_ref.shape[0], online.w2.shape[1]), jnp.float32)
    return jax.lax.fori_loop(0, count, forward, (zeros,) * 3)


class _Loss(NamedTuple):
    """What the backward needs of the heads and the loss (one run)."""

    h2: jax.Array  # [B, H2] ReLU(z2) on s_{t-1}
    d_q: jax.Array  # [B] dL/dV
    d_adv: list  # [B] dL/dA_a for each action a
    d_z2: jax.Array  # [B, H2]


def _td_and_loss(sums, online, target, double, batch_refs, outs, kernel, huber_delta, num_actions):
    """From the forwards' sums (x W2 without b2): δ of Eq. (8), Q(s_{t-1}, a_{t-1}) and the
    IS-weighted loss written to ``outs``; the gradient through Eq. (4) and the heads."""
    on_tm1, tgt_t, on_t = sums
    action_ref, reward_ref, discount_ref, weight_ref = batch_refs
    td_out, q_out, loss_out = outs
    batch = action_ref.shape[0]

    def heads(acc, p):  # (z2, h2 [B, H2], [Q(·, a) [B] for each a]) from x W2's sum
        z2 = acc + p.b2[...][None, :]
        h2 = jnp.maximum(z2, 0.0)
        value = jnp.sum(h2 * p.wv[:, 0][None, :], axis=1) + p.bv[0]
        adv = [jnp.sum(h2 * p.wa[:, a][None, :], axis=1) + p.ba[a] for a in range(num_actions)]
        mean = functools.reduce(jnp.add, adv) / num_actions
        return z2, h2, [(value + a) - mean for a in adv]

    z2, h2, q_tm1 = heads(on_tm1, online)
    q_t_target = heads(tgt_t, target)[2]
    if kernel.branch:
        selector = jax.lax.cond(double, lambda: heads(on_t, online)[2], lambda: q_t_target)
    else:
        q_t_online = heads(on_t, online)[2]
        selector = [
            jnp.where(double, on, tg) for on, tg in zip(q_t_online, q_t_target, strict=True)
        ]
    best, bootstrap = selector[0], q_t_target[0]  # argmax, first index on ties
    for a in range(1, num_actions):
        better = selector[a] > best
        best = jnp.where(better, selector[a], best)
        bootstrap = jnp.where(better, q_t_target[a], bootstrap)
    action = action_ref[...]
    q_taken = q_tm1[0]
    for a in range(1, num_actions):
        q_taken = jnp.where(action == a, q_tm1[a], q_taken)
    td = (reward_ref[...] + discount_ref[...] * bootstrap) - q_taken
    weight = weight_ref[...]
    if huber_delta is None:
        per_sample, slope = 0.5 * jnp.square(td), td
    else:
        quadratic = jnp.minimum(jnp.abs(td), huber_delta)
        per_sample = 0.5 * quadratic**2 + huber_delta * (jnp.abs(td) - quadratic)
        slope = jnp.clip(td, -huber_delta, huber_delta)
    td_out[...] = td
    q_out[...] = q_taken
    loss_out[0] = jnp.sum(weight * per_sample) / batch

    # The backward: dL/dQ(s_{t-1}, a_{t-1}) = -(w / B) ℓ'(δ), through Eq. (4) and the heads.
    d_q = -(weight / batch) * slope  # [B] = dL/dV
    d_adv = [jnp.where(action == a, d_q, 0.0) - d_q / num_actions for a in range(num_actions)]
    d_h2 = d_q[:, None] * online.wv[:, 0][None, :]
    for a in range(num_actions):
        d_h2 = d_h2 + d_adv[a][:, None] * online.wa[:, a][None, :]
    return _Loss(h2, d_q, d_adv, jnp.where(z2 > 0, d_h2, 0.0))


def _loaded(online, nu, name, grad, index):
    """(name, g, old weights, old ν, index): the loads of a step, before the barrier."""
    return name, grad, getattr(online, name)[index], getattr(nu, name)[index], index


def _store(steps, new, new_nu, lr, interpret) -> list:
    """RMSprop of each loaded step, after the barrier; returns the new weights, in order."""
    if not interpret:
        pltriton.debug_barrier()  # every thread's loads of the old values are done
    stored = []
    for name, grad, old, moment, index in steps:
        weight, moment = rmsprop_update(grad, old, moment, lr, DECAY, EPS)
        getattr(new, name)[index] = weight
        getattr(new_nu, name)[index] = moment
        stored.append(weight)
    return stored


def _torso_step(k, obs_ref, d_z2, online, nu, new, new_nu, lr, chunk, interpret, act_ref=None):
    """Chunk k of H1's backward and RMSprop: the old W1, b1, W2 and their ν loaded once.
    With ``act_ref`` (the next step's observation s [D]): returns the chunk's share of the
    forward on s with its new weights, Σ_units ReLU(s W1 + b1) W2 [H2] (else None)."""
    obs_dim = obs_ref.shape[1]
    cols = pl.ds(k * chunk, chunk)
    w2 = online.w2[cols, :]
    first = _first_rows(online, k, chunk, obs_dim)
    z1 = _first_layer(obs_ref, first)
    d_h1 = _dot(d_z2, w2, ((1,), (1,)))  # dz2 W2ᵀ [B, C], the old W2
    g2 = _dot(jnp.maximum(z1, 0.0), d_z2, ((0,), (0,)))  # h1ᵀ dz2 [C, H2]
    d_z1 = jnp.where(z1 > 0, d_h1, 0.0)
    steps = [("w2", g2, w2, nu.w2[cols, :], (cols, slice(None)))]
    for i in range(obs_dim):
        g1 = jnp.sum(obs_ref[:, i][:, None] * d_z1, axis=0)
        steps.append(("w1", g1, first[0][i], nu.w1[i, cols], (i, cols)))
    steps.append(("b1", jnp.sum(d_z1, axis=0), first[1], nu.b1[cols], (cols,)))
    stored = _store(steps, new, new_nu, lr, interpret)
    if act_ref is None:
        return None
    w2_new, *w1_new, b1_new = stored
    z1_act = b1_new
    for i in range(obs_dim):
        z1_act = z1_act + act_ref[i] * w1_new[i]
    return jnp.sum(jnp.maximum(z1_act, 0.0)[:, None] * w2_new, axis=0)


def _head_steps(online, nu, loss: _Loss, num_actions):
    """The loaded steps of b2 and the value and advantage heads."""
    h2, d_q, d_adv = loss.h2, loss.d_q, loss.d_adv
    steps = [
        _loaded(online, nu, "b2", jnp.sum(loss.d_z2, axis=0), (slice(None),)),
        _loaded(online, nu, "wv", jnp.sum(h2 * d_q[:, None], axis=0), (slice(None), 0)),
        _loaded(online, nu, "bv", jnp.sum(d_q), (0,)),
    ]
    for a in range(num_actions):
        grad = jnp.sum(h2 * d_adv[a][:, None], axis=0)
        steps.append(_loaded(online, nu, "wa", grad, (slice(None), a)))
        steps.append(_loaded(online, nu, "ba", jnp.sum(d_adv[a]), (a,)))
    return steps


def _kernel(
    obs_ref,
    next_obs_ref,
    action_ref,
    reward_ref,
    discount_ref,
    weight_ref,
    hp_ref,
    *refs,
    huber_delta,
    kernel,
    num_actions,
    interpret,
    ahead,
):
    """One run: obs_ref, next_obs_ref [B, D]; action_ref [B] int32; reward_ref, discount_ref,
    weight_ref [B]; hp_ref [2] (lr, double as 0 / 1); then the online `Layers`, the target's,
    ν's, with ``ahead`` the next step's observation [D]; the new online and new ν (aliased where
    ``kernel.in_place``), the outputs δ, Q(s_{t-1}, a_{t-1}) [B] and the loss [1], and with
    ``ahead`` the new online net's h1 W2 [H2] on that observation."""
    online, target, nu = Layers(*refs[0:8]), Layers(*refs[8:16]), Layers(*refs[16:24])
    act_ref, outputs = (refs[24], refs[25:]) if ahead else (None, refs[24:])
    new, new_nu = Layers(*outputs[0:8]), Layers(*outputs[8:16])
    chunk, lr, double = kernel.chunk, hp_ref[0], hp_ref[1] > 0
    steps = online.w1.shape[1] // chunk
    sums = _forward_sums(obs_ref, next_obs_ref, online, target, double, steps, kernel)
    batch_refs = (action_ref, reward_ref, discount_ref, weight_ref)
    loss = _td_and_loss(
        sums, online, target, double, batch_refs, outputs[16:19], kernel, huber_delta, num_actions
    )

    def body(k, act_sum):
        share = _torso_step(
            k, obs_ref, loss.d_z2, online, nu, new, new_nu, lr, chunk, interpret, act_ref
        )
        return act_sum if share is None else act_sum + share

    start = jnp.zeros(online.w2.shape[1], jnp.float32) if ahead else 0
    act_sum = jax.lax.fori_loop(0, steps, body, start)
    if ahead:
        outputs[19][...] = act_sum
    _store(_head_steps(online, nu, loss, num_actions), new, new_nu, lr, interpret)


def _forward_kernel(obs_ref, next_obs_ref, hp_ref, *refs, kernel):
    """``kernel.split``'s first kernel, program s of a run's ``forward_programs``: the
    forwards' sums over its H1 / S units (the online `Layers`, the target's), to the blocks
    [1, B, H2] of the three outputs [S, B, H2]."""
    online, target = Layers(*refs[0:8]), Layers(*refs[8:16])
    per = online.w1.shape[1] // kernel.chunk // kernel.forward_programs
    double, first = hp_ref[1] > 0, pl.program_id(0) * per
    sums = _forward_sums(obs_ref, next_obs_ref, online, target, double, per, kernel, first)
    for out, value in zip(refs[16:19], sums, strict=True):
        out[0] = value


def _heads_kernel(
    action_ref,
    reward_ref,
    discount_ref,
    weight_ref,
    hp_ref,
    on_tm1_ref,
    tgt_t_ref,
    on_t_ref,
    *refs,
    huber_delta,
    kernel,
    num_actions,
    interpret,
):
    """``kernel.split``'s second kernel, one program a run: the sums [S, B, H2] added; then
    the heads (b2, wv, bv, wa, ba of the online net, the target's, ν's), δ, the loss, the
    heads' and b2's RMSprop steps (new heads and ν, aliased where ``kernel.in_place``), and
    the outputs δ, Q(s_{t-1}, a_{t-1}) [B], the loss [1] and dL/dz2 [B, H2]."""

    def heads(part):
        return Layers(None, None, None, *part)

    online, target, nu = heads(refs[0:5]), heads(refs[5:10]), heads(refs[10:15])
    new, new_nu = heads(refs[15:20]), heads(refs[20:25])
    td_out, q_out, loss_out, d_z2_out = refs[25:29]

    def total(ref):
        acc = ref[0]
        for s in range(1, kernel.forward_programs):
            acc = acc + ref[s]
        return acc

    sums = (total(on_tm1_ref), total(tgt_t_ref), total(on_t_ref))
    batch_refs = (action_ref, reward_ref, discount_ref, weight_ref)
    double = hp_ref[1] > 0
    outs = (td_out, q_out, loss_out)
    loss = _td_and_loss(
        sums, online, target, double, batch_refs, outs, kernel, huber_delta, num_actions
    )
    d_z2_out[...] = loss.d_z2
    _store(_head_steps(online, nu, loss, num_actions), new, new_nu, hp_ref[0], interpret)


def _torso_kernel(obs_ref, d_z2_ref, hp_ref, *refs, kernel, interpret, ahead):
    """``kernel.split``'s third kernel, program k of a run's H1 / C: chunk k's backward and
    RMSprop (W1, b1, W2 of the online net, ν's, with ``ahead`` the next step's observation
    [D]; the new ones, aliased where ``kernel.in_place``, and with ``ahead`` the chunk's h1 W2
    [H2] on that observation, at [k H2, (k + 1) H2) of an output [H1 / C * H2]). The chunks'
    programs touch disjoint rows."""

    def torso(part):
        return Layers(*part, None, None, None, None, None)

    act_ref, outputs = (refs[6], refs[7:]) if ahead else (None, refs[6:])
    online, nu = torso(refs[0:3]), torso(refs[3:6])
    new, new_nu = torso(outputs[0:3]), torso(outputs[3:6])
    k = pl.program_id(0)
    share = _torso_step(
        k,
        obs_ref,
        d_z2_ref[...],
        online,
        nu,
        new,
        new_nu,
        hp_ref[0],
        kernel.chunk,
        interpret,
        act_ref,
    )
    if ahead:
        h2 = share.shape[0]
        outputs[6][pl.ds(k * h2, h2)] = share


class Update(NamedTuple):
    """`update`'s result for one run."""

    params: Any  # the new online variables
    nu: Any  # RMSprop's new ν, like params
    td_error: jax.Array  # [B] δ
    q_taken: jax.Array  # [B] Q(s_{t-1}, a_{t-1})
    loss: jax.Array  # [] the IS-weighted loss
    act_sums: jax.Array | None = None  # [P, H2] with ``act_obs``: partial sums `q_values` adds


@functools.partial(jax.jit, static_argnames=("huber_delta", "kernel", "interpret"))
def update(
    params: Any,
    target_params: Any,
    nu: Any,
    obs: jax.Array,
    next_obs: jax.Array,
    action: jax.Array,
    reward: jax.Array,
    discount: jax.Array,
    weights: jax.Array,
    lr: jax.Array,
    double: jax.Array,
    huber_delta: float | None = None,
    kernel: Kernel = DEFAULT_KERNEL,
    interpret: bool | None = None,
    act_obs: jax.Array | None = None,
) -> Update:
    """One learner update of a Dueling DQN run (Eq. 8, Algorithm 1 line 17 with RMSprop) in one
    kernel.

    Args:
      params, target_params: online and target variables of a `networks.DuelingQNetwork`
        with two torso layers (`supports`).
      nu: RMSprop's ν, like params.
      obs, next_obs: [B, D] float32 s_{t-1} and s_t, flattened.
      action: [B] int a_{t-1}.
      reward, discount: [B] float32 r_t and γ (1 - terminated).
      weights: [B] float32 IS weights.
      lr: [] learning rate. double: [] bool, Double DQN's argmax.
      huber_delta: None for ½ δ², else the Huber threshold (static).
      kernel: `Kernel` (static).
      interpret: Pallas' interpreter (True) or Triton (False); None: the interpreter where
        lowered for a CPU.
      act_obs: None, or [D] float32, the next step's observation s (flattened): the torso's
        programs then also sum the new online net's h1 W2 on s from the new weights they
        hold, P partial sums [H2] (P = H1 / C with ``kernel.split``, else 1), so that
        `q_values` gives Q(s, ·) without reading the weights again.

    Returns:
      `Update`.
    """
    online, target, moments = layers(params), layers(target_params), layers(nu)
    batch, obs_dim = obs.shape
    num_actions = online.wa.shape[1]
    torso = (online.w1.shape[1], online.w2.shape[1])
    if online.w1.shape[0] != obs_dim or not supports(obs_dim, torso, num_actions, batch, kernel):
        raise ValueError(
            f"fused_dqn.update takes {requirements(kernel)}; got obs [{batch}, {obs_dim}], "
            f"W1 {online.w1.shape}, torso {torso}, {num_actions} actions"
        )
    hp = jnp.stack([jnp.asarray(lr, jnp.float32), jnp.asarray(double).astype(jnp.float32)])
    operands = (
        obs.astype(jnp.float32),
        next_obs.astype(jnp.float32),
        action.astype(jnp.int32),
        reward.astype(jnp.float32),
        discount.astype(jnp.float32),
        weights.astype(jnp.float32),
        hp,
        *online,
        *target,
        *moments,
        *(() if act_obs is None else (jnp.reshape(act_obs, (obs_dim,)).astype(jnp.float32),)),
    )
    call = functools.partial(
        _split_call if kernel.split else _call,
        huber_delta=huber_delta,
        kernel=kernel,
        num_actions=num_actions,
        ahead=act_obs is not None,
    )
    if interpret is not None:
        outputs = call(*operands, interpret=interpret)
    else:
        outputs = jax.lax.platform_dependent(
            *operands,
            cpu=functools.partial(call, interpret=True),
            default=functools.partial(call, interpret=False),
        )
    return Update(
        params=variables(Layers(*outputs[0:8])),
        nu=variables(Layers(*outputs[8:16])),
        td_error=outputs[16],
        q_taken=outputs[17],
        loss=outputs[18][0],
        act_sums=(None if act_obs is None else jnp.reshape(outputs[19], (-1, online.w2.shape[1]))),
    )


def q_values(params: Any, act_sums: jax.Array) -> jax.Array:
    """Q(s, ·) [A] of Eq. (4) from `Update.act_sums` of s: the heads of ``params`` (the new
    online variables) on ReLU(Σ_p act_sums[p] + b2)."""
    p = layers(params)
    h2 = jnp.maximum(jnp.sum(act_sums, axis=0) + p.b2, 0.0)
    return dueling_aggregation(h2 @ p.wv[:, 0] + p.bv[0], h2 @ p.wa + p.ba)


def _float32_like(arrays) -> list:
    """A float32 output of each array's shape (the new weights or ν)."""
    return [jax.ShapeDtypeStruct(x.shape, jnp.float32) for x in arrays]


def _td_q_loss_shapes(batch: int) -> list:
    """The outputs δ and Q(s_{t-1}, a_{t-1}) [B], and the loss [1]."""
    column = jax.ShapeDtypeStruct((batch,), jnp.float32)
    return [column, column, jax.ShapeDtypeStruct((1,), jnp.float32)]


def _compiler_params(kernel: Kernel) -> pltriton.CompilerParams:
    """Triton's warps and pipelining stages of each of the update's kernels."""
    return pltriton.CompilerParams(num_warps=kernel.num_warps, num_stages=kernel.num_stages)


def _act_sums_shape(parts: int, h2: int) -> list:
    """With ``ahead``: the output of the torso's P partial sums [P * H2]."""
    return [jax.ShapeDtypeStruct((parts * h2,), jnp.float32)]


def _call(*operands, huber_delta, kernel, num_actions, interpret, ahead):
    """The ``pallas_call`` of `update`: one program, whole arrays."""
    weights_and_nu = operands[7:15] + operands[23:31]  # online, then ν: the new ones' shapes
    out_shape = _float32_like(weights_and_nu) + _td_q_loss_shapes(operands[0].shape[0])
    if ahead:
        out_shape += _act_sums_shape(1, operands[9].shape[1])
    aliases = {7 + i: i for i in range(8)} | {23 + i: 8 + i for i in range(8)}
    return pl.pallas_call(
        functools.partial(
            _kernel,
            huber_delta=huber_delta,
            kernel=kernel,
            num_actions=num_actions,
            interpret=interpret,
            ahead=ahead,
        ),
        out_shape=out_shape,
        input_output_aliases=aliases if kernel.in_place else {},
        interpret=interpret,
        compiler_params=_compiler_params(kernel),
    )(*operands)


def _split_call(*operands, huber_delta, kernel, num_actions, interpret, ahead):
    """`update`'s three ``pallas_call``s with ``kernel.split`` (`_call`'s operands and
    outputs): the forwards over a grid of S programs, the heads, the torso over H1 / C."""
    obs, next_obs, action, reward, discount, weight, hp = operands[:7]
    online, target, nu = (Layers(*operands[i : i + 8]) for i in (7, 15, 23))
    batch, h2 = obs.shape[0], online.w2.shape[1]
    params = _compiler_params(kernel)
    programs = kernel.forward_programs
    sum_shape = jax.ShapeDtypeStruct((programs, batch, h2), jnp.float32)
    sums = pl.pallas_call(
        functools.partial(_forward_kernel, kernel=kernel),
        out_shape=[sum_shape] * 3,
        grid=(programs,),
        out_specs=[pl.BlockSpec((1, batch, h2), lambda s: (s, 0, 0))] * 3,
        interpret=interpret,
        compiler_params=params,
    )(obs, next_obs, hp, *online, *target)

    head_arrays = [*online[3:], *target[3:], *nu[3:]]  # b2, wv, bv, wa, ba of each
    offset = 5 + 3  # the batch's four columns and hp, then the three sums
    heads = pl.pallas_call(
        functools.partial(
            _heads_kernel,
            huber_delta=huber_delta,
            kernel=kernel,
            num_actions=num_actions,
            interpret=interpret,
        ),
        out_shape=[
            *_float32_like((*online[3:], *nu[3:])),
            *_td_q_loss_shapes(batch),
            jax.ShapeDtypeStruct((batch, h2), jnp.float32),
        ],
        input_output_aliases=(
            {offset + i: i for i in range(5)} | {offset + 10 + i: 5 + i for i in range(5)}
            if kernel.in_place
            else {}
        ),
        interpret=interpret,
        compiler_params=params,
    )(action, reward, discount, weight, hp, *sums, *head_arrays)
    new_heads, new_nu_heads = heads[0:5], heads[5:10]
    td, q_taken, loss, d_z2 = heads[10:14]

    torso_arrays = [*online[:3], *nu[:3]]  # w1, b1, w2, then their ν
    chunks = online.w1.shape[1] // kernel.chunk
    torso = pl.pallas_call(
        functools.partial(_torso_kernel, kernel=kernel, interpret=interpret, ahead=ahead),
        out_shape=_float32_like(torso_arrays) + (_act_sums_shape(chunks, h2) if ahead else []),
        grid=(chunks,),
        input_output_aliases={3 + i: i for i in range(6)} if kernel.in_place else {},
        interpret=interpret,
        compiler_params=params,
    )(obs, d_z2, hp, *torso_arrays, *operands[31:])
    return (
        *torso[0:3],
        *new_heads,
        *torso[3:6],
        *new_nu_heads,
        td,
        q_taken,
        loss,
        *torso[6:],
    )
