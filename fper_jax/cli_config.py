"""The command line's schema and its resolution into a `Plan`, all before anything compiles.

``key=value`` arguments are parsed with OmegaConf's grammar and checked against `CliConfig`, a
structured config whose defaults are the chosen preset's values: unknown keys, wrong types and
malformed lists are `UsageError`s naming the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import re
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from fper_jax import envs, presets
from fper_jax.config import VARIANTS, TrainConfig
from fper_jax.loop import RunSpec, sweep_specs

CONFIG_FILE = "config.yaml"
# Keys that change how fast a run goes, not what it computes: `resume=` accepts them.
SPEED_KEYS = ("host_workers", "compile_cache")
PAPER_SEEDS = 5  # the paper reports five seeds (Section 5)
BUDGETS = ("auto", "quick", "paper")
# Budgets that fit a laptop CPU: about a minute for `python -m fper_jax.train env=cartpole`.
QUICK_BUDGETS: dict[str, dict[str, Any]] = {
    "cartpole": dict(total_steps=20_000, seeds=2, variant=["per", "fper_lp"]),
    # 10k random steps, then 30k of learning: by 40k, 80-85% of the Table 2 halfcheetah runs
    # (20 seeds per variant) and about half of the ant runs had crossed 500
    "halfcheetah": dict(total_steps=40_000, seeds=2, variant=["per", "fper"]),
    "ant": dict(total_steps=40_000, seeds=2, variant=["per", "fper"]),
}
# Envs whose budget=auto is quick only where the backend is a CPU (elsewhere the paper's).
CPU_ONLY_QUICK = ("halfcheetah", "ant")


class UsageError(ValueError):
    """Bad command-line input: a one-line message for the user, exit status 2."""


def _train_fields() -> list[tuple[str, Any, dataclasses.Field]]:
    """`TrainConfig`'s fields as command-line keys (tuples become lists for OmegaConf)."""
    hints = typing.get_type_hints(TrainConfig)
    fields = []
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("env", "mu"):  # the CLI's own env and mu (a grid) come first
            continue
        kind, default = hints[f.name], f.default
        if typing.get_origin(kind) is tuple:
            kind, default = list[typing.get_args(kind)[0]], list(default)
        value = (
            dataclasses.field(default_factory=lambda d=default: list(d))
            if isinstance(default, list)
            else dataclasses.field(default=default)
        )
        fields.append((f.name, kind, value))
    return fields


CliConfig = dataclasses.make_dataclass(
    "CliConfig",
    [
        ("env", str, dataclasses.field(default="cartpole")),
        (
            "variant",
            list[str],
            dataclasses.field(default_factory=lambda: ["per", "cer", "fper_lp"]),
        ),
        ("mu", list[float], dataclasses.field(default_factory=lambda: [0.9])),
        ("seed", int, dataclasses.field(default=0)),
        ("seeds", int, dataclasses.field(default=PAPER_SEEDS)),
        ("budget", str, dataclasses.field(default="auto")),
        ("out", str | None, dataclasses.field(default=None)),
        ("resume", str | None, dataclasses.field(default=None)),
        ("checkpoint_every", int, dataclasses.field(default=0)),
        ("devices", int, dataclasses.field(default=0)),
        ("compile_cache", str, dataclasses.field(default="auto")),
        *_train_fields(),
    ],
)
CliConfig.__doc__ = """Every command-line key: the CLI's own, then every `TrainConfig` field (so
a new training setting is a key at once). Defaults are CartPole's; the chosen preset's replace
them."""


HELP: dict[str, str] = {
    "env": "preset (cartpole, lunarlander, halfcheetah, ant) or gym:<gymnasium id>",
    "variant": "replay variant(s), a list is a grid: " + ", ".join(VARIANTS),
    "mu": "freshness factor(s) in (0, 1] for fper/fper_lp, a list is a grid",
    "seed": "first seed",
    "seeds": "number of seeds: runs seed .. seed+seeds-1",
    "budget": "auto (without total_steps: quick on cartpole, and on halfcheetah/ant on a CPU; "
    "else paper), quick, paper",
    "out": "run folder (default runs/<env>-<YYYYmmdd-HHMMSS>); must not exist",
    "resume": "run folder to continue from its last checkpoint (other keys: host_workers only)",
    "checkpoint_every": "env steps per chunk and checkpoint (0: about a tenth of the run)",
    "devices": "local devices to shard the runs axis over (0: all); bridged envs use one",
    "compile_cache": "folder of JAX's persistent compilation cache (auto: "
    "~/.cache/fper_jax/jax, none: off)",
    "agent": "dueling_dqn, ddpg or td3",
    "total_steps": "env steps per run (a multiple of eval_every)",
    "eval_every": "env steps between evaluations",
    "eval_episodes": "greedy episodes per evaluation",
    "batch_size": "replay batch size (<= capacity)",
    "capacity": "replay buffer size",
    "learning_starts": "env steps before the first gradient update",
    "hidden": "layer widths, e.g. [512,128]",
    "target_period": "learner updates between target copies (DQN)",
    "eps_decay_steps": "env steps of the linear epsilon decay (DQN)",
    "random_steps": "env steps of uniform random actions (DDPG/TD3)",
    "policy_delay": "TD3 learner updates per actor update",
    "optimizer": "rmsprop or adam",
    "huber_delta": "Huber loss threshold, null for a squared TD loss",
    "threshold": "eval return defining steps to threshold",
    "host_workers": "worker processes stepping a gym: env's host envs (0: in this process)",
    "mjx_ls_iterations": "MJX line-search cap for halfcheetah/ant (preset: 8 / 4; null: "
    "brax's own, 50 / 4)",
    "mjx_iterations": "MJX Newton-iteration cap for halfcheetah/ant (null: brax's own, 4 / 1)",
    "run_width": "runs vmapped together per device; W>=1: a run's result does not depend on "
    "its sweep, 0: all in one batch, fastest (null: 1 on CPU, else 0)",
    "lr": "learning rate",
    "gamma": "discount",
    "tau": "soft target update rate (DDPG/TD3)",
    "eps_start": "initial exploration epsilon (DQN)",
    "eps_end": "final exploration epsilon (DQN)",
    "noise": "Gaussian exploration noise (DDPG/TD3)",
    "policy_noise": "TD3 target policy noise",
    "noise_clip": "TD3 target noise clip",
    "double": "Double DQN targets (true/false)",
    "alpha": "priority exponent",
    "beta0": "initial importance-sampling exponent, annealed to 1",
    "anneal_beta": "anneal beta from beta0 to 1 over total_steps (false: fixed at beta0)",
    "priority_eps": "priority epsilon added to |td|",
}
KEYS = tuple(f.name for f in dataclasses.fields(CliConfig))
assert set(HELP) == set(KEYS), f"keys without help: {set(KEYS) ^ set(HELP)}"
LIST_KEYS = ("variant", "mu", "hidden")
_TYPE_NAMES = {
    "variant": "a variant name or a list [a,b]",
    "mu": "a number or a list of numbers [a,b]",
    "hidden": "an integer or a list of integers [a,b]",
    "out": "a path",
    "resume": "a path",
    "huber_delta": "a number or null",
    "mjx_ls_iterations": "an integer or null",
    "mjx_iterations": "an integer or null",
    "run_width": "an integer or null",
}
_TRAIN_KEYS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("env", "mu"))


def _type_name(key: str) -> str:
    if key in _TYPE_NAMES:
        return _TYPE_NAMES[key]
    value = getattr(CliConfig(), key)
    if isinstance(value, bool):
        return "true or false"
    return {int: "an integer", float: "a number", str: "a string"}[type(value)]


@dataclasses.dataclass(frozen=True)
class Plan:
    """A validated command: what to run and where to write it."""

    settings: Mapping[str, Any]  # every key of CliConfig, resolved; written to config.yaml
    config: TrainConfig
    specs: tuple[RunSpec, ...]
    chunk_steps: int  # env steps per compiled call, checkpoint and progress update
    out: Path
    resume: bool
    bridged: bool  # host-side gymnasium env: one device; resume starts new episodes


def parse_overrides(argv: Sequence[str]) -> dict[str, Any]:
    """``key=value`` strings -> {key: python value}; lists where `LIST_KEYS` take them."""
    values: dict[str, Any] = {}
    for arg in argv:
        key, sep, raw = arg.partition("=")
        key = key.strip()
        if not sep:
            raise UsageError(f"expected key=value, got {arg!r} (see --help)")
        if key not in KEYS:
            raise UsageError(f"unknown key {key!r}; known keys: {', '.join(KEYS)}")
        if key in values:
            raise UsageError(f"key {key!r} given twice")
        if not raw.strip():
            raise UsageError(f"{key}= has no value; expected {_type_name(key)}")
        try:
            value = OmegaConf.to_container(OmegaConf.from_dotlist([f"{key}={raw}"]))[key]
        except Exception:
            raise UsageError(
                f"malformed value {raw!r} for {key}; expected {_type_name(key)}"
            ) from None
        values[key] = value
    return values


def _typed(key: str, value: Any, raw: Any = None) -> Any:
    """``value`` checked and converted to the schema's type of ``key``."""
    shown = value if raw is None else raw
    if key in LIST_KEYS and not isinstance(value, list):
        value = [value]
    if key not in LIST_KEYS and isinstance(value, list | dict):
        raise UsageError(f"{key} takes one value, not {shown!r}; expected {_type_name(key)}")
    if isinstance(value, list) and any(isinstance(v, list | dict) for v in value):
        raise UsageError(f"{key}={shown!r}: nested lists are not allowed")
    if isinstance(value, str) and "${" in value:
        raise UsageError(f"{key}={shown!r}: interpolations are not allowed")
    try:
        node = OmegaConf.merge(OmegaConf.structured(CliConfig), {key: value})
        return OmegaConf.to_container(node)[key]
    except OmegaConfBaseException:
        raise UsageError(f"bad value {shown!r} for {key}; expected {_type_name(key)}") from None


def env_preset(env: str) -> tuple[str, TrainConfig]:
    """(preset name, preset) for an env argument; ``gym:<id>`` picks by its action space."""
    if env in presets.PRESETS:
        return env, presets.PRESETS[env]
    prefix = envs.GYM_PREFIX
    if env.startswith(prefix) and len(env) > len(prefix):
        try:
            spec = envs.make(env).spec
        except ValueError as e:
            raise UsageError(str(e).splitlines()[0]) from None
        name = "cartpole" if spec.is_discrete else "halfcheetah"
        preset = dataclasses.replace(
            presets.PRESETS[name], env=env, mjx_ls_iterations=None, mjx_iterations=None
        )
        return name, preset
    raise UsageError(
        f"unknown env {env!r}; allowed: {', '.join(presets.PRESETS)}, {prefix}<gymnasium id>"
    )


def preset_defaults(env: str) -> dict[str, Any]:
    """The CliConfig defaults for ``env``: its preset, paper variants, five seeds."""
    name, preset = env_preset(env)
    train = {k: getattr(preset, k) for k in _TRAIN_KEYS}
    train["hidden"] = list(preset.hidden)
    base = dataclasses.asdict(CliConfig())
    return {
        **base,
        **train,
        "env": env,
        "variant": list(presets.PAPER_VARIANTS[name]),
        "mu": [preset.mu],
    }


def is_bridged(env: str) -> bool:
    """Whether ``env`` runs through the host-side gymnasium bridge."""
    return envs.ALIASES.get(env, env).startswith(envs.GYM_PREFIX)


def _check_positive(name: str, value: float, upper: float | None = None, zero_ok=False) -> None:
    low_ok = value >= 0 if zero_ok else value > 0
    if not (math.isfinite(value) and low_ok and (upper is None or value <= upper)):
        low = "[0" if zero_ok else "(0"
        allowed = f"{low}, {upper}]" if upper is not None else f"{low}, inf)"
        raise UsageError(f"{name}={value!r} is not allowed; expected a number in {allowed}")


def _slug(env: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", env)


def _load_saved(folder: Path) -> dict[str, Any]:
    path = folder / CONFIG_FILE
    if not path.is_file():
        raise UsageError(f"resume={str(folder)!r}: no {CONFIG_FILE} there; not a run folder")
    try:
        saved = OmegaConf.to_container(OmegaConf.load(path))
    except Exception:
        raise UsageError(f"resume={str(folder)!r}: cannot read {path}") from None
    if not isinstance(saved, dict):
        raise UsageError(f"resume={str(folder)!r}: {path} is not a mapping")
    unknown = sorted(set(saved) - set(KEYS))
    if unknown:
        raise UsageError(f"resume={str(folder)!r}: unknown keys {unknown} in {path}")
    return saved


def resolve(argv: Sequence[str], now: datetime.datetime | None = None) -> Plan:
    """Parses and validates a command line into a `Plan`; raises `UsageError`.

    Nothing is written and nothing is compiled here. With ``resume=<folder>`` the settings
    come from ``<folder>/config.yaml`` and no other key may be given.
    """
    overrides = parse_overrides(argv)
    resume = "resume" in overrides
    if resume:
        others = [k for k in overrides if k not in ("resume", *SPEED_KEYS)]
        if others:
            raise UsageError(
                f"resume= takes no other key but {', '.join(SPEED_KEYS)} (got "
                f"{', '.join(others)}); the run continues with its {CONFIG_FILE}"
            )
        folder = Path(str(_typed("resume", overrides["resume"])))
        if not folder.is_dir():
            raise UsageError(f"resume={str(folder)!r}: no such run folder")
        speed = {k: overrides[k] for k in SPEED_KEYS if k in overrides}
        overrides = _load_saved(folder)
        overrides.update(speed, out=str(folder), resume=str(folder))

    env = str(_typed("env", overrides.get("env", "cartpole")))
    values = preset_defaults(env)
    budget = str(_typed("budget", overrides.get("budget", "auto")))
    if budget not in BUDGETS:
        raise UsageError(f"budget={budget!r} is not allowed; expected one of {', '.join(BUDGETS)}")
    if budget == "auto":
        quick = env in QUICK_BUDGETS and "total_steps" not in overrides
        if quick and env in CPU_ONLY_QUICK:
            import jax

            quick = jax.default_backend() == "cpu"
        budget = "quick" if quick else "paper"
    if budget == "quick":
        if env not in QUICK_BUDGETS:
            raise UsageError(
                f"budget=quick is only defined for {', '.join(QUICK_BUDGETS)}; "
                f"for env={env!r} use budget=paper or set total_steps"
            )
        values.update(QUICK_BUDGETS[env])
    values["budget"] = budget
    for key, value in overrides.items():
        values[key] = _typed(key, value)
    cli = CliConfig(**values)

    if cli.seeds < 1:
        raise UsageError(f"seeds={cli.seeds} is not allowed; expected an integer >= 1")
    if cli.seed < 0 or cli.seed + cli.seeds > 2**31:
        raise UsageError(f"seed={cli.seed} is not allowed; expected 0 <= seed < 2**31 - seeds")
    if not cli.variant or len(set(cli.variant)) != len(cli.variant):
        raise UsageError(f"variant={cli.variant} must be a non-empty list without repeats")
    for variant in cli.variant:
        if variant not in VARIANTS:
            raise UsageError(f"unknown variant {variant!r}; allowed: {', '.join(VARIANTS)}")
    if not cli.mu or len(set(cli.mu)) != len(cli.mu):
        raise UsageError(f"mu={cli.mu} must be a non-empty list without repeats")
    for mu in cli.mu:
        if not (math.isfinite(mu) and 0.0 < mu <= 1.0):
            raise UsageError(f"mu={mu!r} is not allowed; expected a number in (0, 1]")
    _check_positive("lr", cli.lr)
    _check_positive("gamma", cli.gamma, 1.0, zero_ok=True)
    _check_positive("tau", cli.tau, 1.0)
    _check_positive("alpha", cli.alpha, zero_ok=True)
    _check_positive("beta0", cli.beta0, 1.0, zero_ok=True)
    _check_positive("priority_eps", cli.priority_eps)
    _check_positive("eps_start", cli.eps_start, 1.0, zero_ok=True)
    _check_positive("eps_end", cli.eps_end, 1.0, zero_ok=True)
    for name in ("noise", "policy_noise", "noise_clip"):
        _check_positive(name, getattr(cli, name), zero_ok=True)
    if not cli.hidden or any(h < 1 for h in cli.hidden):
        raise UsageError(f"hidden={cli.hidden} is not allowed; expected a list of integers >= 1")
    if cli.optimizer not in ("rmsprop", "adam"):
        raise UsageError(f"optimizer={cli.optimizer!r} is not allowed; expected rmsprop or adam")

    train = {k: getattr(cli, k) for k in _TRAIN_KEYS}
    train["hidden"] = tuple(cli.hidden)
    try:
        config = TrainConfig(env=env, mu=cli.mu[0], **train).validate()
    except ValueError as e:
        raise UsageError(str(e)) from None

    n_evals = config.total_steps // config.eval_every
    if cli.checkpoint_every == 0:
        # the largest divisor of n_evals giving at least ten chunks (one eval each if short)
        per_chunk = (
            max(k for k in range(1, n_evals // 10 + 1) if n_evals % k == 0)
            if (n_evals >= 10)
            else 1
        )
        cli.checkpoint_every = per_chunk * config.eval_every
    chunk = cli.checkpoint_every
    if chunk < 0 or chunk % config.eval_every or config.total_steps % chunk:
        raise UsageError(
            f"checkpoint_every={chunk} is not allowed; expected 0 or a multiple of "
            f"eval_every={config.eval_every} that divides total_steps={config.total_steps}"
        )

    import jax  # the backend starts only for valid input

    n_devices = jax.device_count()
    if not 0 <= cli.devices <= n_devices:
        raise UsageError(
            f"devices={cli.devices} is not allowed; expected 0 (all) to {n_devices} here"
        )
    from fper_jax import sharding

    try:
        cli.run_width = sharding.resolve_run_width(cli.run_width, is_bridged(env))
    except ValueError as e:
        raise UsageError(str(e)) from None
    if resume and "run_width" not in overrides:  # a folder from before run_width: one batch
        cli.run_width = 0
    config = dataclasses.replace(config, run_width=cli.run_width)

    if cli.out is None:
        stamp = (now or datetime.datetime.now()).strftime("%Y%m%d-%H%M%S")
        cli.out = str(Path("runs") / f"{_slug(env)}-{stamp}")
    out = Path(cli.out)
    if not resume and out.exists():
        raise UsageError(
            f"out={cli.out!r} already exists; pass resume={cli.out} to continue it, or another out"
        )
    seeds = range(cli.seed, cli.seed + cli.seeds)
    specs = tuple(sweep_specs(cli.variant, cli.mu, seeds))
    settings = dataclasses.asdict(cli)
    settings["resume"] = None
    return Plan(
        settings=settings,
        config=config,
        specs=specs,
        chunk_steps=chunk,
        out=out,
        resume=resume,
        bridged=is_bridged(env),
    )


def help_text(env: str = "cartpole") -> str:
    """``--help``: usage, then every key with its default (for ``env``) and meaning."""
    try:
        defaults = preset_defaults(env)
    except UsageError:
        env, defaults = "cartpole", preset_defaults("cartpole")
    quick = {**defaults, **QUICK_BUDGETS.get(env, {})}
    lines = [
        "usage: python -m fper_jax.train [key=value ...]",
        "",
        "Trains a sweep (variant x mu x seeds, one vmapped program) on a preset and writes a",
        "run folder: config.yaml, metrics.csv, summary.json, curves.png, checkpoints/.",
        "A list value (variant=[per,fper] mu=[0.8,0.9]) forms a grid.",
        f"Defaults shown for env={env}.",
    ]
    if env in QUICK_BUDGETS:
        budget = " ".join(
            f"{k}={v}".replace(" ", "").replace("'", "") for k, v in QUICK_BUDGETS[env].items()
        )
        lines += [
            f"budget=auto on {env} without total_steps"
            + (" on a CPU" if env in CPU_ONLY_QUICK else "")
            + f" is budget=quick: {budget} (shown);",
            f"budget=paper: total_steps={defaults['total_steps']} seeds={PAPER_SEEDS} "
            f"variant=[{','.join(defaults['variant'])}].",
        ]
    lines.append("")
    width = max(len(k) for k in KEYS)
    for key in KEYS:
        default = quick[key]
        shown = "null" if default is None else str(default).replace(" ", "").replace("'", "")
        lines.append(f"  {key:<{width}}  {shown:<22} {HELP[key]}")
    return "\n".join(lines)
