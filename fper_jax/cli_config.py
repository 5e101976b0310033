"""The command line's schema and its resolution into a `Plan`, all before anything compiles.

``key=value`` arguments are parsed with OmegaConf's grammar and checked against `CliConfig`, a
structured config whose defaults are the chosen preset's values: unknown keys, wrong types and
malformed lists are `UsageError`s naming the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import datetime
import re
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from fper_jax import execution, presets
from fper_jax.config import (
    ENV_ALIASES,
    GYM_PREFIX,
    VARIANTS,
    RunSpec,
    TracedConfig,
    TrainConfig,
    help_of,
    setting,
    sweep_specs,
)

CONFIG_FILE = "config.yaml"
# Keys that change how fast a run goes, not what it computes: `resume=` accepts them.
SPEED_KEYS = ("host_workers", "compile_cache", "logger")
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


def _field(cls: type, name: str) -> dataclasses.Field:
    return next(f for f in dataclasses.fields(cls) if f.name == name)


_MU_TYPE = "a number or a list of numbers [a,b]"


_OWN = (  # the command line's own keys; the training settings follow (`fields`)
    ("env", str, setting("cartpole", help_of(_field(TrainConfig, "env")))),
    (
        "variant",
        list[str],
        setting(
            ["per", "cer", "fper_lp"],
            "replay variant(s), a list is a grid: " + ", ".join(VARIANTS),
            "a variant name or a list [a,b]",
        ),
    ),
    ("mu", list[float], setting([0.9], help_of(_field(TracedConfig, "mu")), _MU_TYPE)),
    ("seed", int, setting(0, "first seed")),
    ("seeds", int, setting(PAPER_SEEDS, "number of seeds: runs seed .. seed+seeds-1")),
    (
        "budget",
        str,
        setting(
            "auto",
            "auto (without total_steps: quick on cartpole, and on halfcheetah/ant on a CPU; "
            "else paper), quick, paper",
        ),
    ),
    (
        "out",
        str | None,
        setting(
            None, "run folder (default runs/<env>-<YYYYmmdd-HHMMSS>); must not exist", "a path"
        ),
    ),
    (
        "resume",
        str | None,
        setting(
            None,
            "run folder to continue from its last checkpoint (other keys: host_workers only)",
            "a path",
        ),
    ),
    (
        "checkpoint_every",
        int,
        setting(0, "env steps per chunk and checkpoint (0: about a tenth of the run)"),
    ),
    (
        "devices",
        int,
        setting(0, "local devices to shard the runs axis over (0: all); bridged envs use one"),
    ),
    (
        "compile_cache",
        str,
        setting(
            "auto",
            "folder of JAX's persistent compilation cache (auto: ~/.cache/fper_jax/jax, none: off)",
        ),
    ),
    (
        "logger",
        list[str],
        setting(
            ["csv"],
            "csv (metrics.csv, always written) and/or tensorboard (<out>/tensorboard/, one "
            "event stream per run)",
            "a logger name or a list [a,b]",
        ),
    ),
)
_TRAIN_KEYS = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("env", "execution")
)
EXECUTION_KEYS = execution.KEYS  # `Execution`'s fields, keys of their own
_TRACED_KEYS = tuple(f.name for f in dataclasses.fields(TracedConfig) if f.name != "mu")


def _schema_fields() -> list[tuple[str, Any, dataclasses.Field]]:
    """The settings' fields as command-line keys, help included (tuples become lists)."""
    rows = list(_OWN)
    groups = (
        (TrainConfig, _TRAIN_KEYS),
        (execution.Execution, EXECUTION_KEYS),
        (TracedConfig, _TRACED_KEYS),
    )
    for cls, names in groups:
        hints = typing.get_type_hints(cls)
        for name in names:
            f, kind = _field(cls, name), hints[name]
            default = f.default
            if typing.get_origin(kind) is tuple:
                kind, default = list[typing.get_args(kind)[0]], list(default)
            rows.append((name, kind, dataclasses.field(default=default, metadata=f.metadata)))
    # list defaults need factories in a dataclass
    return [
        (name, kind, _with_factory(f)) if isinstance(f.default, list) else (name, kind, f)
        for name, kind, f in rows
    ]


def _with_factory(f: dataclasses.Field) -> dataclasses.Field:
    default = f.default
    return dataclasses.field(default_factory=lambda: list(default), metadata=f.metadata)


CliConfig = dataclasses.make_dataclass("CliConfig", _schema_fields())
CliConfig.__doc__ = """Every command-line key: the CLI's own, then every `TrainConfig`,
`fper_jax.execution.Execution` and `TracedConfig` field (so a new setting is a key at once).
Defaults are CartPole's; the chosen preset's replace them."""

KEYS = tuple(f.name for f in dataclasses.fields(CliConfig))
HELP: dict[str, str] = {f.name: help_of(f) for f in dataclasses.fields(CliConfig)}
LIST_KEYS = ("variant", "mu", "hidden", "logger")
_FIELDS = {f.name: f for f in dataclasses.fields(CliConfig)}


def _type_name(key: str) -> str:
    type_name = _FIELDS[key].metadata.get("type_name")
    if type_name is not None:
        return type_name
    value = getattr(CliConfig(), key)
    if isinstance(value, bool):
        return "true or false"
    return {int: "an integer", float: "a number", str: "a string"}[type(value)]


@dataclasses.dataclass(frozen=True)
class Plan:
    """A validated command: what to run and where to write it."""

    settings: Mapping[str, Any]  # every key of CliConfig, resolved; written to config.yaml
    config: TrainConfig
    traced: TracedConfig  # the traced defaults; each run's mu comes from its spec
    specs: tuple[RunSpec, ...]
    chunk_steps: int  # env steps per compiled call, checkpoint and progress update
    out: Path
    resume: bool
    bridged: bool  # host-side gymnasium env: one device; resume starts new episodes
    header: str = ""  # what was chosen for the env, for the progress display
    warnings: tuple[str, ...] = ()  # settings that run but make little sense, one line each


_AGENT_NAMES = {"dueling_dqn": "Dueling DQN", "ddpg": "DDPG", "td3": "TD3"}


def _header(env: str, preset_name: str, config: TrainConfig, threshold_given: bool) -> str:
    """E.g. "gym:Acrobot-v1: discrete, Dueling DQN preset, threshold -100 from the env spec"."""
    gym = env.startswith(GYM_PREFIX)
    kind = ("discrete, " if preset_name == "cartpole" else "continuous, ") if gym else ""
    preset = f"{_AGENT_NAMES[presets.PRESETS[preset_name].config.agent]} preset"
    if config.agent != presets.PRESETS[preset_name].config.agent:
        preset += f", agent {_AGENT_NAMES[config.agent]}"
    if config.threshold is None:
        threshold = "no threshold" + ("" if threshold_given else " (the env spec has none)")
    else:
        source = "" if threshold_given or not gym else " from the env spec"
        threshold = f"threshold {config.threshold:g}{source}"
    return f"{env}: {kind}{preset}, {threshold}"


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


def _cli_value(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_cli_value(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def command_line(settings: Mapping[str, Any]) -> str:
    """``key=value ...`` that `resolve` reads back as ``settings`` (Python values)."""
    return " ".join(f"{key}={_cli_value(value)}" for key, value in settings.items())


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


def env_preset(env: str) -> tuple[str, presets.Preset]:
    """(preset name, preset) for an env argument; ``gym:<id>`` picks by its action space."""
    if env in presets.PRESETS:
        return env, presets.PRESETS[env]
    prefix = GYM_PREFIX
    if env.startswith(prefix) and len(env) > len(prefix):
        try:
            from fper_jax import envs  # builds the env: imports gymnasium and jax

            spec = envs.make(env).spec
        except ValueError as e:
            raise UsageError(str(e).splitlines()[0]) from None
        import gymnasium

        name = "cartpole" if spec.is_discrete else "halfcheetah"
        base = presets.PRESETS[name]
        threshold = gymnasium.spec(env[len(prefix) :]).reward_threshold
        config = dataclasses.replace(
            base.config,
            env=env,
            mjx_ls_iterations=None,
            mjx_iterations=None,
            threshold=None if threshold is None else float(threshold),
        )
        return name, dataclasses.replace(base, config=config)
    raise UsageError(
        f"unknown env {env!r}; allowed: {', '.join(presets.PRESETS)}, {prefix}<gymnasium id>"
    )


def preset_defaults(env: str) -> dict[str, Any]:
    """The CliConfig defaults for ``env``: its preset, paper variants, five seeds."""
    _, preset = env_preset(env)
    values = {k: getattr(preset.config, k) for k in _TRAIN_KEYS}
    values.update({k: getattr(preset.traced, k) for k in _TRACED_KEYS})
    values["hidden"] = list(preset.config.hidden)
    base = dataclasses.asdict(CliConfig())
    return {
        **base,
        **values,
        "env": env,
        "variant": list(preset.variants),
        "mu": [preset.traced.mu],
    }


def is_bridged(env: str) -> bool:
    """Whether ``env`` runs through the host-side gymnasium bridge."""
    return ENV_ALIASES.get(env, env).startswith(GYM_PREFIX)


def shorten(text: str, limit: int = 120) -> str:
    """``text`` cut to ``limit`` characters (a value echoed in a one-line error)."""
    return text if len(text) <= limit else text[: limit - 15] + f"... ({len(text)} chars)"


def one_line(message: str, limit: int = 120) -> str:
    """An error message on one line, each word (e.g. an echoed value) cut to ``limit``."""
    return " ".join(shorten(word, limit) for word in message.split())


def _os_error(key: str, path: Path, e: OSError) -> UsageError:
    return UsageError(f"{key}={shorten(str(path))!r}: {e.strerror or e}")


def _exists(path: Path, key: str) -> bool:
    try:
        return path.exists()
    except OSError as e:  # e.g. a name too long for the file system
        raise _os_error(key, path, e) from None


def _is_dir(path: Path, key: str) -> bool:
    try:
        return path.is_dir()
    except OSError as e:
        raise _os_error(key, path, e) from None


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


def resolve(
    argv: Sequence[str],
    now: datetime.datetime | None = None,
    before_backend: Callable[[], Any] | None = None,
) -> Plan:
    """Parses and validates a command line into a `Plan`; raises `UsageError`.

    Nothing is written and nothing is compiled here. With ``resume=<folder>`` the settings
    come from ``<folder>/config.yaml`` and no other key may be given.
    """
    return plan_of(parse_overrides(argv), now, before_backend)


def plan_of(
    overrides: Mapping[str, Any],
    now: datetime.datetime | None = None,
    before_backend: Callable[[], Any] | None = None,
) -> Plan:
    """`resolve` for ``{key: value}`` settings already parsed (Python values: lists, numbers,
    strings, None); the same checks and errors as the command line's.

    ``before_backend`` runs once, right before the first check that needs JAX's backend (the
    device count; the backend kind for budget=auto on halfcheetah/ant), so everything that can
    be checked without it fails first, fast, and the CLI can set the backend up in between.
    """
    started = []

    def backend():
        if before_backend is not None and not started:
            started.append(before_backend())
        import jax

        return jax

    unknown = [k for k in overrides if k not in KEYS]
    if unknown:
        raise UsageError(f"unknown key {unknown[0]!r}; known keys: {', '.join(KEYS)}")
    overrides = dict(overrides)
    resume = "resume" in overrides
    if resume:
        others = [k for k in overrides if k not in ("resume", *SPEED_KEYS)]
        if others:
            raise UsageError(
                f"resume= takes no other key but {', '.join(SPEED_KEYS)} (got "
                f"{', '.join(others)}); the run continues with its {CONFIG_FILE}"
            )
        folder = Path(str(_typed("resume", overrides["resume"]))).expanduser()
        if not _is_dir(folder, "resume"):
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
            quick = backend().default_backend() == "cpu"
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
    loggers = ("csv", "tensorboard")
    if not cli.logger or len(set(cli.logger)) != len(cli.logger) or set(cli.logger) - set(loggers):
        raise UsageError(
            f"logger={cli.logger} is not allowed; expected a list without repeats of "
            f"{', '.join(loggers)}"
        )
    seeds = range(cli.seed, cli.seed + cli.seeds)
    try:
        specs = tuple(sweep_specs(cli.variant, cli.mu, seeds))
        traced = TracedConfig(mu=cli.mu[0], **{k: getattr(cli, k) for k in _TRACED_KEYS})
        train = {k: getattr(cli, k) for k in _TRAIN_KEYS}
        how = execution.Execution(**{k: getattr(cli, k) for k in EXECUTION_KEYS})
        config = TrainConfig(env=env, execution=how, **{**train, "hidden": tuple(cli.hidden)})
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

    n_devices = backend().device_count()  # the backend starts only for valid input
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
    from fper_jax import loop

    n_sharded = 1 if is_bridged(env) else (cli.devices or n_devices)
    try:  # how each step is computed, chosen once here and recorded in config.yaml
        how = loop.plan_execution(config, len(specs), n_sharded)
    except ValueError as e:
        raise UsageError(str(e).splitlines()[0]) from None
    config = dataclasses.replace(config, execution=how)
    for key in EXECUTION_KEYS:
        setattr(cli, key, getattr(how, key))

    if cli.out is None:
        stamp = (now or datetime.datetime.now()).strftime("%Y%m%d-%H%M%S")
        cli.out = str(Path("runs") / f"{_slug(env)}-{stamp}")
    cli.out = str(Path(cli.out).expanduser())
    out = Path(cli.out)
    if not resume and _exists(out, "out"):
        raise UsageError(
            f"out={cli.out!r} already exists; pass resume={cli.out} to continue it, or another out"
        )
    settings = dataclasses.asdict(cli)
    settings["resume"] = None
    return Plan(
        settings=settings,
        config=config,
        traced=traced,
        specs=specs,
        chunk_steps=chunk,
        out=out,
        resume=resume,
        bridged=is_bridged(env),
        header=_header(env, env_preset(env)[0], config, "threshold" in overrides),
        warnings=_warnings(config),
    )


def _warnings(config: TrainConfig) -> tuple[str, ...]:
    """Settings that are valid but would learn nothing."""
    notes = []
    if config.total_steps <= config.learning_starts:
        notes.append(
            f"total_steps={config.total_steps} is not above learning_starts="
            f"{config.learning_starts}: no gradient update will run"
        )
    elif config.agent != "dueling_dqn" and config.total_steps <= config.random_steps:
        notes.append(
            f"total_steps={config.total_steps} is not above random_steps={config.random_steps}: "
            "every action will be random"
        )
    return tuple(notes)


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
