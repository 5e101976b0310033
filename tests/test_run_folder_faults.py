"""The run folder under faults, through the CLI in subprocesses: ``kill -9`` during a save, a
truncated or deleted file in the newest checkpoint, two processes on one folder, a changed
``config.yaml``, and a 2-process sweep killed after its first checkpoint; and the folder lock
(`fper_jax.run_lock`) itself.

Every case ends in exit 0 with the uninterrupted run's ``metrics.csv`` (byte for byte) and
``summary.json``, or in exit 2 with one line on stderr and nothing written. The subprocesses
share one compilation cache folder, so only the first compiles.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fper_jax import run_lock
from fper_jax.cli_config import UsageError
from tests import local_cluster

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "hidden=[32,32]",
    "total_steps=2000",
    "eval_every=200",
    "checkpoint_every=200",
    "capacity=500",
    "learning_starts=100",
    "eval_episodes=3",
    "seeds=2",
    "variant=[per,fper_lp]",
]
DEADLINE_S = 300


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("compile_cache")


def start(argv, cache, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "fper_jax.train", *argv, f"compile_cache={cache}"],
        cwd=REPO,
        env={**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def finish(process):
    """(exit code, stdout, stderr's report lines): errors, warnings and any traceback, not the
    progress bar or informational lines. The full stderr is kept in ``process.stderr_text``."""
    try:
        out, err = process.communicate(timeout=DEADLINE_S)
    finally:
        local_cluster.kill_group(process)
    process.stderr_text = err
    lines = [
        line
        for line in err.splitlines()
        if line.startswith(("error", "warning:", "Traceback", "  File "))
        or re.match(r"\w+(Error|Exception)\b", line)
    ]
    return process.returncode, out, lines


def cli(argv, cache):
    return finish(start(argv, cache))


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def assert_same_results(folder: Path, reference: Path) -> None:
    assert (folder / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    assert json.loads((folder / "summary.json").read_text()) == json.loads(
        (reference / "summary.json").read_text()
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    """An uninterrupted run of `TINY` (the first of two fresh runs racing into one folder)."""
    folder = tmp_path_factory.mktemp("faults") / "reference"
    racers = [start([*TINY, f"out={folder}"], cache) for _ in range(2)]
    results = [finish(p) for p in racers]
    codes = sorted(code for code, _, _ in results)
    assert codes == [0, 2], [p.stderr_text[-3000:] for p in racers]
    winner = racers[[code for code, _, _ in results].index(0)]
    _, _, loser_lines = results[[code for code, _, _ in results].index(2)]
    assert len(loser_lines) == 1, loser_lines
    assert loser_lines[0] in (
        f"error: out={str(folder)!r} is in use by process {winner.pid} on {os.uname().nodename}; "
        "wait for it to finish or stop it",
        f"error: out={str(folder)!r} already exists; pass resume={folder} to continue it, "
        "or another out",
    )
    assert not (folder / run_lock.LOCK_FILE).exists()  # released at the end
    return folder


def damaged_copy(reference: Path, tmp_path: Path, steps=("2000",), how="truncate") -> Path:
    folder = tmp_path / "run"
    shutil.copytree(reference, folder)
    for step in steps:
        sweep = folder / "checkpoints" / step / "sweep"
        files = [p for p in sweep.rglob("*") if p.is_file() and p.parent.name == "d"]
        for path in files:
            if how == "truncate":
                with open(path, "r+b") as f:
                    f.truncate(path.stat().st_size // 2)
            else:
                path.unlink()
        if how == "delete":
            (sweep / "manifest.ocdbt").unlink()
    return folder


def test_truncated_newest_checkpoint_resumes_from_the_previous(reference, tmp_path, cache):
    folder = damaged_copy(reference, tmp_path)
    code, _, lines = cli([f"resume={folder}"], cache)
    assert code == 0, lines
    assert len(lines) == 1 and lines[0].startswith("warning: damaged checkpoint (2000: "), lines
    assert lines[0].endswith("moved to checkpoints_damaged/; resuming from step 1800")
    assert_same_results(folder, reference)
    assert sorted(os.listdir(folder / "checkpoints")) == ["1800", "2000"]


def test_two_resumes_at_once_one_runs_one_names_it(reference, tmp_path, cache):
    """Deleted files in the newest checkpoint; two resumes of the folder start together."""
    folder = damaged_copy(reference, tmp_path, how="delete")
    racers = [start([f"resume={folder}"], cache) for _ in range(2)]
    results = [finish(p) for p in racers]
    codes = [code for code, _, _ in results]
    assert sorted(codes) == [0, 2], [p.stderr_text[-3000:] for p in racers]
    winner, (_, _, lines) = racers[codes.index(0)], results[codes.index(2)]
    assert lines == [
        f"error: resume={str(folder)!r} is in use by process {winner.pid} on "
        f"{os.uname().nodename}; wait for it to finish or stop it"
    ]
    assert results[codes.index(0)][2][0].startswith("warning: damaged checkpoint (2000: ")
    assert_same_results(folder, reference)


def test_no_intact_checkpoint_stops_in_one_line(reference, tmp_path, cache):
    folder = damaged_copy(reference, tmp_path, steps=("1800", "2000"))
    before = snapshot(folder)
    code, _, lines = cli([f"resume={folder}"], cache)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"error: resume={str(folder)!r}: no intact checkpoint (2000: ")
    assert snapshot(folder) == before


@pytest.mark.parametrize("total_steps", [4000, 1000])
def test_changed_config_is_refused(reference, tmp_path, cache, total_steps):
    """Raising total_steps (β would jump back) or lowering it below the last checkpoint."""
    folder = tmp_path / "run"
    shutil.copytree(reference, folder)
    config = folder / "config.yaml"
    config.write_text(
        config.read_text().replace("total_steps: 2000", f"total_steps: {total_steps}")
    )
    before = snapshot(folder)
    code, _, lines = cli([f"resume={folder}"], cache)
    assert code == 2
    assert lines == [
        f"error: resume={str(folder)!r}: config.yaml differs from the config of checkpoint 2000 "
        f"(total_steps: 2000 -> {total_steps}); a run resumes with the config that made it: "
        "undo the change, or start a new run with out="
    ]
    assert snapshot(folder) == before


def test_a_key_added_later_keeps_old_folders_resumable_and_a_change_refused(
    reference, tmp_path, cache
):
    """A folder written before ``replay_kernels`` existed (no such line) resumes; changing it
    from its old behaviour is refused like any result key."""
    folder = tmp_path / "run"
    shutil.copytree(reference, folder)
    config = folder / "config.yaml"
    text = config.read_text()
    assert "replay_kernels: jax" in text
    config.write_text(
        "".join(line for line in text.splitlines(True) if "replay_kernels" not in line)
    )
    code, _, lines = cli([f"resume={folder}"], cache)
    assert code == 0, lines
    config.write_text(text.replace("replay_kernels: jax", "replay_kernels: pallas"))
    code, _, lines = cli([f"resume={folder}"], cache)
    assert code == 2
    assert lines == [
        f"error: resume={str(folder)!r}: config.yaml differs from the config of checkpoint 2000 "
        '(replay_kernels: "jax" -> "pallas"); a run resumes with the config that made it: '
        "undo the change, or start a new run with out="
    ]


def test_sigkill_during_a_save_then_resume_matches(reference, tmp_path, cache):
    """Killed while orbax writes a checkpoint (its temporary folder exists); the dead run's
    lock file is left behind, and the resume takes it over."""
    folder = tmp_path / "killed"
    process = start([*TINY, f"out={folder}"], cache)
    checkpoints = folder / "checkpoints"
    try:
        deadline = time.monotonic() + DEADLINE_S
        while not (checkpoints.is_dir() and any("tmp" in p for p in os.listdir(checkpoints))):
            if process.poll() is not None:
                finish(process)
                raise AssertionError(f"ended before a save was caught: {process.stderr_text}")
            assert time.monotonic() < deadline
            time.sleep(0.001)
        process.send_signal(signal.SIGKILL)
    finally:
        process.communicate()
        local_cluster.kill_group(process)
    assert process.returncode == -signal.SIGKILL
    lock = folder / run_lock.LOCK_FILE
    assert lock.read_text().split()[0] == str(process.pid)  # stale: its holder is dead
    code, _, lines = cli([f"resume={folder}"], cache)
    assert code == 0, lines
    assert_same_results(folder, reference)
    assert not lock.exists()


# ---- the lock itself, in this process and a child ----------------------------------------


def test_lock_names_the_holder_and_is_released(tmp_path):
    folder = tmp_path / "a" / "run"
    with run_lock.hold(folder, create=True):
        pid, host = (folder / run_lock.LOCK_FILE).read_text().split()
        assert pid == str(os.getpid()) and host == os.uname().nodename
        with pytest.raises(UsageError) as e, run_lock.hold(folder, create=False):
            pass
        assert str(e.value) == (
            f"resume={str(folder)!r} is in use by process {os.getpid()} on {host}; "
            "wait for it to finish or stop it"
        )
        with (
            pytest.raises(UsageError, match="is in use by process"),
            run_lock.hold(folder, create=True),
        ):
            pass
        (folder / "config.yaml").write_text("x: 1\n")
    assert not (folder / run_lock.LOCK_FILE).exists()
    with pytest.raises(UsageError) as e, run_lock.hold(folder, create=True):
        pass
    assert str(e.value).endswith(
        "already exists; pass resume=" + str(folder) + " to continue it, or another out"
    )
    with run_lock.hold(folder, create=False):  # free again
        pass


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    (folder / run_lock.LOCK_FILE).write_text(f"{dead} somehost\n")
    with run_lock.hold(folder, create=False):
        assert (folder / run_lock.LOCK_FILE).read_text().split()[0] == str(os.getpid())


def test_lock_held_by_another_process(tmp_path):
    folder = tmp_path / "run"
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom pathlib import Path\nfrom fper_jax import run_lock\n"
            f"with run_lock.hold(Path({str(folder)!r}), create=True):\n"
            "    print('held', flush=True)\n    sys.stdin.read()\n",
        ],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "held"
        with (
            pytest.raises(UsageError, match=rf"is in use by process {child.pid} on "),
            run_lock.hold(folder, create=False),
        ):
            pass
    finally:
        child.communicate("")
    assert child.returncode == 0
    with run_lock.hold(folder, create=False):
        pass


def test_failed_fresh_run_leaves_no_folder(tmp_path):
    folder = tmp_path / "run"
    with pytest.raises(RuntimeError), run_lock.hold(folder, create=True):
        raise RuntimeError("before anything was written")
    assert not folder.exists()
    with pytest.raises(RuntimeError), run_lock.hold(folder, create=True):
        (folder / "config.yaml").write_text("x: 1\n")
        raise RuntimeError("after config.yaml")
    assert (folder / "config.yaml").is_file() and not (folder / run_lock.LOCK_FILE).exists()


@pytest.mark.parametrize("where", ["/proc/x/run", "long"])
def test_unusable_folder_is_one_usage_error(tmp_path, where):
    folder = Path(where) if where != "long" else tmp_path / ("n" * 300)
    with pytest.raises(UsageError) as e, run_lock.hold(folder, create=True):
        pass
    message = str(e.value)
    assert message.startswith("out=") and "cannot use this folder (" in message
    assert "\n" not in message and len(message) < 300


# ---- several processes ---------------------------------------------------------------------


def test_two_process_sweep_killed_after_its_first_checkpoint_resumes(reference, tmp_path, cache):
    """`TINY` as a 2-process job (2 host devices each): killed once its first checkpoint is
    written, resumed by the same 2-process command, it ends with the one-process run's
    metrics (at run width 1 a run's floats do not depend on devices or processes)."""
    folder = tmp_path / "run"
    argv = [*TINY, f"out={folder}", f"compile_cache={cache}"]
    port = local_cluster.free_port()
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
        "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}",
        "JAX_NUM_PROCESSES": "2",
    }
    logs = [tmp_path / f"process_{i}.err" for i in range(2)]
    job = [
        subprocess.Popen(
            [sys.executable, "-m", "fper_jax.train", *argv],
            cwd=REPO,
            env={**env, "JAX_PROCESS_ID": str(i)},
            stdout=subprocess.DEVNULL,
            stderr=log.open("w"),
            start_new_session=True,
        )
        for i, log in enumerate(logs)
    ]
    try:
        deadline = time.monotonic() + DEADLINE_S
        checkpoints = folder / "checkpoints"
        while not (checkpoints.is_dir() and any(p.isdigit() for p in os.listdir(checkpoints))):
            assert all(p.poll() is None for p in job), [log.read_text()[-2000:] for log in logs]
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(0.02)
    finally:
        for process in job:
            local_cluster.kill_group(process)
            process.wait()
    assert all(p.returncode == -signal.SIGKILL for p in job)
    record = json.loads(next(checkpoints.glob("*/run/metadata")).read_text())
    assert record["process_count"] == 2 and len(record["digests"]) == 2

    finished, _ = local_cluster.launch(
        [f"resume={folder}", f"compile_cache={cache}"], 2, 2, DEADLINE_S
    )
    assert [f.returncode for f in finished] == [0, 0], [f.stderr[-2000:] for f in finished]
    assert_same_results(folder, reference)

    code, _, lines = cli([f"resume={folder}"], cache)  # one process: refused in one line
    assert code == 2
    assert lines == [
        f"error: resume={str(folder)!r}: checkpoint 2000 was written by 2 processes; resume it "
        "with as many (this is 1)"
    ]
