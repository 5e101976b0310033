"""How a training step is computed: the code paths and kernel parameters, as one frozen setting.

`Execution` holds every such choice that is not a shape of the run (`TrainConfig.replay_kernels`
and `TrainConfig.run_width` stay there, as they were already recorded and passed down). A field
left at ``"auto"`` / ``None`` is chosen by `resolve` from plain facts of the sweep
(`Facts`: the backend, the runs a device vmaps, the agent, the env); the loop passes the
resolved values down as arguments and the command line records them in ``config.yaml`` and
``summary.json``. Nothing here imports jax, and nothing reads a mutable module global.
"""

from __future__ import annotations

import dataclasses

from fper_jax.schema import setting

UPDATES = ("auto", "xla", "fused")
UPDATE_KERNELS = ("auto", "wide", "narrow")
NARROW_MAX_RUNS = 8  # the widest vmap (runs a device) that update_kernel=auto makes narrow
JOINT_FORWARD_MAX_RUNS = 8  # the widest vmap that joint_forward=null turns on (off a CPU)
PALLAS_SCAN_UNROLL = 4  # scan_unroll=null with Pallas replay kernels on a GPU, short env step
REPLAY_WARPS = 8  # Triton warps per program of the replay kernels
ONE_KERNEL_DRAWS = 32  # the most draws a replay step takes in one kernel (replay_ahead)


@dataclasses.dataclass(frozen=True)
class Execution:
    """How a step is computed; ``auto`` / ``null`` fields are chosen by `resolve`."""

    update: str = setting(
        "auto",
        "Dueling DQN's update: xla, or fused (Pallas kernels: Triton on a GPU, the interpreter "
        "on a CPU); auto: fused on a GPU with RMSprop where the network fits, else xla",
    )
    update_kernel: str = setting(
        "auto",
        "the fused update's kernel: wide, or narrow (four forward programs a run); auto: "
        f"narrow up to {NARROW_MAX_RUNS} runs a device where it fits",
    )
    act_ahead: bool | None = setting(
        None,
        "act on Q(s_t) summed by the fused update's kernel (true/false; null: with update=fused)",
        "true, false or null",
    )
    replay_ahead: bool | None = setting(
        None,
        "run each step's priority update in the next step's replay kernel (true/false; null: "
        f"with replay_kernels=pallas and batch_size <= {ONE_KERNEL_DRAWS})",
        "true, false or null",
    )
    replay_warps: int = setting(REPLAY_WARPS, "Triton warps per program of the replay kernels")
    scan_unroll: int | None = setting(
        None,
        "training steps per trip of the compiled loop (null: 4 with replay_kernels=pallas on a "
        "GPU and an env stepped on the device without MJX, else 1)",
        "an integer or null",
    )
    joint_forward: bool | None = setting(
        None,
        "DQN's XLA update: the forwards on s_{t-1} and s_t as one (true/false; null: off a "
        f"CPU up to {JOINT_FORWARD_MAX_RUNS} runs a device)",
        "true, false or null",
    )
    fused_rmsprop: bool = setting(
        False, "DQN's XLA update: the torso's RMSprop steps as Pallas kernels (true/false)"
    )
    fused_input_grad: bool = setting(
        False, "with fused_rmsprop: the kernel also computes the layer below's gradient"
    )

    def __post_init__(self) -> None:
        if self.update not in UPDATES:
            raise ValueError(f"update={self.update!r} is not allowed; expected auto, xla or fused")
        if self.update_kernel not in UPDATE_KERNELS:
            raise ValueError(
                f"update_kernel={self.update_kernel!r} is not allowed; expected auto, wide or "
                "narrow"
            )
        for name in ("replay_warps", "scan_unroll"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or value < 1):
                raise ValueError(f"{name}={value!r} is not allowed; expected an integer >= 1")
        if self.replay_warps & (self.replay_warps - 1):
            raise ValueError(
                f"replay_warps={self.replay_warps} is not allowed; expected a power of two"
            )

    @property
    def resolved(self) -> bool:
        """Whether no field is left to `resolve`. Where the runs a device vmaps are not known
        (a library sweep at run width 0), ``update_kernel`` may stay auto and ``joint_forward``
        null: the agent then applies `update_kernel_for` / `joint_forward_for` to its vmap's
        width."""
        return self.update != "auto" and None not in (
            self.act_ahead,
            self.replay_ahead,
            self.scan_unroll,
        )


KEYS = tuple(f.name for f in dataclasses.fields(Execution))


@dataclasses.dataclass(frozen=True)
class Facts:
    """What `resolve` decides from: plain values of the sweep, known before anything traces."""

    backend: str  # jax.default_backend(): "cpu", "gpu", "tpu"
    runs: int | None  # runs one device vmaps together; None: not known yet (`runs_per_device`)
    vmapped: bool  # the runs are vmapped (run width other than 1)
    dqn: bool  # the agent is Dueling DQN
    optimizer: str
    replay_kernels: str  # TrainConfig.replay_kernels
    batch_size: int
    kernels_fitting: tuple[str, ...]  # of "wide", "narrow": the fused update takes the network
    short_step: bool  # an env stepped on the device with a cheap reset (not MJX, not a bridge)


def resolve(execution: Execution, facts: Facts) -> Execution:
    """``execution`` with every ``auto`` / ``null`` field chosen from ``facts``; raises
    ValueError for an explicit choice the sweep cannot take."""
    on_gpu = facts.backend == "gpu"
    update = execution.update
    if update == "fused":
        if not facts.dqn or facts.optimizer != "rmsprop":
            raise ValueError("update=fused needs agent=dueling_dqn and optimizer=rmsprop")
        if not facts.kernels_fitting:
            raise ValueError("update=fused does not take this network, batch and env (README)")
    if update == "auto":
        fits = facts.dqn and facts.optimizer == "rmsprop" and bool(facts.kernels_fitting)
        update = "fused" if on_gpu and fits else "xla"
    kernel = execution.update_kernel
    if kernel == "auto" and facts.runs is not None:
        kernel = update_kernel_for(facts.runs, facts.kernels_fitting)
    elif update == "fused" and kernel != "auto" and kernel not in facts.kernels_fitting:
        raise ValueError(f"update_kernel={kernel} does not take this network, batch and env")
    act_ahead = execution.act_ahead
    if act_ahead and update != "fused":
        raise ValueError("act_ahead=true needs update=fused")
    act_ahead = update == "fused" if act_ahead is None else act_ahead
    one_kernel = facts.replay_kernels == "pallas" and facts.batch_size <= ONE_KERNEL_DRAWS
    replay_ahead = execution.replay_ahead
    if replay_ahead and not one_kernel:
        raise ValueError(
            f"replay_ahead=true needs replay_kernels=pallas and batch_size <= {ONE_KERNEL_DRAWS}"
        )
    replay_ahead = one_kernel if replay_ahead is None else replay_ahead
    unroll = execution.scan_unroll
    if unroll is None:
        pallas_on_gpu = facts.replay_kernels == "pallas" and on_gpu
        unroll = PALLAS_SCAN_UNROLL if pallas_on_gpu and facts.short_step else 1
    joint = execution.joint_forward
    off = facts.backend == "cpu" or not facts.dqn or update == "fused" or not facts.vmapped
    if joint is None and off:
        joint = False
    if joint is None and facts.runs is not None:
        joint = joint_forward_for(facts.runs)
    if execution.fused_rmsprop and facts.optimizer != "rmsprop":
        raise ValueError("fused_rmsprop=true needs optimizer=rmsprop")
    return dataclasses.replace(
        execution,
        update=update,
        update_kernel=kernel,
        act_ahead=act_ahead,
        replay_ahead=replay_ahead,
        scan_unroll=unroll,
        joint_forward=joint,
    )


def update_kernel_for(runs: int, kernels_fitting: tuple[str, ...]) -> str:
    """``update_kernel=auto`` at ``runs`` runs a device: narrow up to `NARROW_MAX_RUNS` where
    the network fits it, else wide (an agent applies it in its trace where ``runs`` was not
    known when the sweep was built)."""
    narrow = runs <= NARROW_MAX_RUNS and "narrow" in kernels_fitting
    return "narrow" if narrow else "wide"


def joint_forward_for(runs: int) -> bool:
    """``joint_forward=null`` off a CPU at ``runs`` vmapped runs a device."""
    return runs <= JOINT_FORWARD_MAX_RUNS


def runs_per_device(run_width: int, n_runs: int | None, n_devices: int) -> int | None:
    """The runs one device vmaps together: 1 at run width 1 (no vmap), W at W > 1, a device's
    share of the (padded) sweep at W = 0; None where W = 0 and the sweep's size is unknown."""
    if run_width >= 1:
        return run_width
    if n_runs is None:
        return None
    return -(-n_runs // n_devices)
