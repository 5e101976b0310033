"""logger=tensorboard: one event stream per run, read back and compared with metrics.csv."""

import contextlib
import io
import math
import struct
from pathlib import Path

from tensorboardX.proto import event_pb2

from fper_jax import results, tensorboard, train

TINY = [
    "hidden=[32,32]",
    "total_steps=600",
    "eval_every=200",
    "checkpoint_every=200",
    "capacity=300",
    "learning_starts=100",
    "eval_episodes=2",
    "seeds=2",
    "variant=[per,fper]",
    "mu=0.8",
    "compile_cache=none",
]


def read_scalars(folder: Path) -> dict[str, dict[int, float]]:
    """{tag: {step: value}} of every event file in ``folder`` (TFRecord framing: length,
    its CRC, the Event proto, its CRC); a later event for the same step wins, as in
    TensorBoard."""
    scalars: dict[str, dict[int, float]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, {})[event.step] = value.simple_value
    return scalars


def run_main(argv):
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return train.main(argv)


def assert_streams_match_metrics(folder: Path):
    for run in results.load(folder).runs:
        got = read_scalars(tensorboard.run_folder(folder, run.variant, run.mu, run.seed))
        for column, tag in tensorboard.TAGS.items():
            values = (
                getattr(run, column)
                if run.freshness is None or column not in run.freshness
                else run.freshness[column]
            )
            want = {
                int(s): float(v) for s, v in zip(run.step, values, strict=True) if math.isfinite(v)
            }
            assert got.get(tag, {}) == want, (run.variant, run.seed, tag)


def test_one_stream_per_run_with_the_metrics_rows(tmp_path):
    folder = tmp_path / "tb"
    assert run_main([*TINY, "logger=[csv,tensorboard]", f"out={folder}"]) == 0
    names = sorted(
        p.relative_to(folder / "tensorboard").as_posix() for p in folder.glob("tensorboard/*/*/*")
    )
    assert names == ["fper/mu0.8/seed0", "fper/mu0.8/seed1", "per/mu1/seed0", "per/mu1/seed1"]
    assert_streams_match_metrics(folder)
    assert read_scalars(folder / "tensorboard/per/mu1/seed0")["return/eval"].keys() == {
        200,
        400,
        600,
    }


def test_a_resumed_run_rewrites_its_streams(tmp_path):
    folder = tmp_path / "tb"
    plan = train.resolve([*TINY, "logger=tensorboard", f"out={folder}"])
    init, run = train.build_sweep(plan)
    calls = []

    def run_then_interrupt(state, hps, n_steps, *rest, **kw):
        if calls:
            raise KeyboardInterrupt
        calls.append(n_steps)
        return run(state, hps, n_steps, *rest, **kw)

    with contextlib.suppress(KeyboardInterrupt):
        train.execute(plan, (init, run_then_interrupt), progress=False)
    assert run_main([f"resume={folder}"]) == 0
    assert_streams_match_metrics(folder)
