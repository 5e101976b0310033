"""Several processes as several hosts, and the CPU's cores by default (`fper_jax.distributed`).

The multi-process job is the README's command: ``python -m fper_jax.train ...`` started twice
on localhost with the standard ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID`` variables, each process with 2 forced host devices (4 in all, so the 6-run
sweep pads to 8), CPU collectives through gloo. Its run folder, written by process 0, must hold
the same bytes of ``metrics.csv`` as the same sweep in one process on one device: at run width 1
(the CPU default) each run's floats depend on its own setting only (`fper_jax.sharding`), so
neither the device count, the padding nor the process count may change them. The same holds
for the CLI's default on a CPU, one host device per core. Every subprocess runs under a hard
deadline that kills its whole process group (`tests.local_cluster`).
"""

import json
import os
import subprocess
import sys

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from fper_jax import distributed
from tests import local_cluster

# the CLI's tiny CartPole sweep: 2 variants x 3 seeds = 6 runs, learning from step 100
SWEEP = [
    "env=cartpole",
    "variant=[per,fper]",
    "mu=[0.9]",
    "seeds=3",
    "total_steps=600",
    "eval_every=200",
    "checkpoint_every=200",
    "hidden=[32,32]",
    "capacity=300",
    "learning_starts=100",
    "eval_episodes=2",
    "compile_cache=none",
]
N_RUNS, N_EVALS = 6, 3
# Not JAX_DISABLE_MOST_OPTIMIZATIONS, though it would halve the compile time: with it, the
# 2-process job's losses differed from the 1-process run's in the 3rd significant digit at the
# first evaluation after learning began, and so did one process on 4 vs 1 devices (jax 0.10.2,
# XLA:CPU): run width 1 makes a run's floats independent of its sweep at the default level
# only. At the default level they are identical.
FAST = {"JAX_PLATFORMS": "cpu"}
DEADLINE_S = 600


def run_cli(argv, env_changes, timeout_s=DEADLINE_S):
    """``python -m fper_jax.train argv`` in one process, killed (its group) at the deadline."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(FAST, **env_changes)
    process = subprocess.Popen(
        [sys.executable, "-m", "fper_jax.train", *argv],
        cwd=local_cluster.REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = process.communicate(timeout=timeout_s)
    finally:
        local_cluster.kill_group(process)
    assert process.returncode == 0, err[-3000:]
    return out, err


def test_readme_shows_the_command_this_test_runs():
    readme = " ".join((local_cluster.REPO / "README.md").read_text().replace("\\\n", " ").split())
    command = " ".join(["python -m fper_jax.train", *SWEEP, "out=runs/two_processes"])
    assert command in readme
    assert "XLA_FLAGS=--xla_force_host_platform_device_count=2 " + command in readme


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    """The sweep in one process on one device: the reference run folder."""
    folder = tmp_path_factory.mktemp("one") / "run"
    run_cli([*SWEEP, f"out={folder}"], {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"})
    return folder


def assert_same_results(reference, folder):
    """Same bytes of metrics.csv, same summary.json."""
    assert (folder / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    summary = json.loads((folder / "summary.json").read_text())
    assert summary == json.loads((reference / "summary.json").read_text())


def test_reference_sweep_has_every_run_and_learned(one_device):
    rows = (one_device / "metrics.csv").read_text().splitlines()[1:]
    runs = {tuple(row.split(",")[:3]) for row in rows}
    assert len(rows) == N_RUNS * N_EVALS and len(runs) == N_RUNS
    losses = [float(row.split(",")[6]) for row in rows if row.split(",")[3] == "600"]
    assert all(loss == loss for loss in losses)  # finite: the learner ran
    finals = {tuple(row.split(",")[4:7]) for row in rows if row.split(",")[3] == "600"}
    assert len(finals) > 1  # the runs differ from each other


def test_two_processes_write_the_one_process_results(one_device, tmp_path):
    folder = tmp_path / "run"
    finished, groups = local_cluster.launch(
        [*SWEEP, f"out={folder}"], 2, 2, DEADLINE_S, extra_env=FAST
    )
    for f in finished:
        assert f.returncode == 0 and not f.killed, f"process {f.process_id}: {f.stderr[-3000:]}"
        assert f"process {f.process_id} of 2: 2 of 4 devices" in f.stderr.splitlines()
        assert "final return" in f.stdout
    assert not any(local_cluster.group_alive(g) for g in groups)
    assert_same_results(one_device, folder)
    saved = yaml.safe_load((folder / "config.yaml").read_text())
    assert saved["seeds"] == 3 and saved["out"] == str(folder)


@pytest.mark.skipif(distributed.cores() < 2, reason="one core: the default is one device")
def test_default_cpu_devices_write_the_one_device_results(one_device, tmp_path):
    """No XLA_FLAGS, no devices=: one host device per core, the same bytes."""
    folder = tmp_path / "run"
    run_cli([*SWEEP, f"out={folder}"], {})
    assert_same_results(one_device, folder)
    probe = (
        "import sys; from fper_jax import distributed; distributed.start(sys.argv[1:]); "
        "import jax; print(jax.device_count())"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    counts = {}
    for argv in ([], ["devices=1"], ["devices=0"]):
        done = subprocess.run(
            [sys.executable, "-c", probe, *argv],
            env={**env, "JAX_PLATFORMS": "cpu"},
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        counts[" ".join(argv)] = int(done.stdout)
    cores = distributed.cores()
    assert counts == {"": cores, "devices=1": 1, "devices=0": cores}


def test_a_missing_coordinator_is_killed_at_the_deadline(tmp_path):
    """Process 1 of 2 alone waits for a coordinator that never comes: killed, group and all."""
    finished, groups = local_cluster.launch(
        [*SWEEP, f"out={tmp_path / 'run'}"], 2, 2, 15, process_ids=[1], extra_env=FAST
    )
    assert [(f.process_id, f.killed) for f in finished] == [(1, True)]
    assert not any(local_cluster.group_alive(g) for g in groups)
    assert not (tmp_path / "run").exists()


def test_stop_when_kills_a_running_job(tmp_path):
    """The hook a kill-and-resume test uses: both processes are killed, groups and all."""
    polls = []
    finished, groups = local_cluster.launch(
        [*SWEEP, f"out={tmp_path / 'run'}"],
        2,
        2,
        DEADLINE_S,
        extra_env=FAST,
        stop_when=lambda: polls.append(1) or len(polls) >= 3,
    )
    assert len(polls) == 3
    assert [(f.process_id, f.killed, f.returncode) for f in finished] == [
        (0, True, -9),
        (1, True, -9),
    ]
    assert not any(local_cluster.group_alive(g) for g in groups)


def test_a_failing_coordinator_ends_the_job(tmp_path):
    """Process 0 stops on bad input: it exits 2 at once, one line (no shutdown barrier after
    joining, if it joined), and the job ends long before the deadline, no process left
    behind."""
    argv = [*SWEEP, f"out={tmp_path / 'run'}"]
    bad = [*(a for a in argv if not a.startswith("mu=")), "mu=[1.5]"]
    finished, groups = local_cluster.launch(
        argv, 2, 2, DEADLINE_S, extra_env=FAST, argv_of={0: bad}
    )
    coordinator = finished[0]
    assert coordinator.process_id == 0 and not coordinator.killed
    assert coordinator.returncode == 2
    assert coordinator.stderr.splitlines()[-1] == (
        "error: mu=1.5 is not allowed; expected a number in (0, 1]"
    )
    assert finished[1].killed or finished[1].returncode != 0
    assert not any(local_cluster.group_alive(g) for g in groups)


@pytest.mark.parametrize(
    ("environ", "message"),
    [
        (
            {"JAX_COORDINATOR_ADDRESS": "h:1"},
            "JAX_COORDINATOR_ADDRESS set but not JAX_NUM_PROCESSES, JAX_PROCESS_ID: a "
            "multi-host run needs all three of JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
            "JAX_PROCESS_ID",
        ),
        (
            {"JAX_COORDINATOR_ADDRESS": "h", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"},
            "JAX_COORDINATOR_ADDRESS='h' is not host:port",
        ),
        (
            {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"},
            "JAX_NUM_PROCESSES='two' is not an integer",
        ),
        (
            {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2"},
            "JAX_PROCESS_ID=2 is not allowed; expected 0 to 1",
        ),
        (
            {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "0", "JAX_PROCESS_ID": "0"},
            "JAX_NUM_PROCESSES=0 is not allowed; expected >= 1",
        ),
    ],
)
def test_malformed_cluster_variables_are_refused(environ, message):
    with pytest.raises(distributed.LaunchError) as e:
        distributed.cluster_from_env(environ)
    assert str(e.value) == message


def test_cluster_variables_are_read():
    assert distributed.cluster_from_env({"PATH": "/bin"}) is None
    environ = {
        "JAX_COORDINATOR_ADDRESS": " 10.0.0.1:1234 ",
        "JAX_NUM_PROCESSES": "4",
        "JAX_PROCESS_ID": "3",
    }
    assert distributed.cluster_from_env(environ) == distributed.Cluster("10.0.0.1:1234", 4, 3)


def test_cli_refuses_a_partial_cluster_in_one_line(tmp_path):
    """Valid arguments (bad ones are refused first), one of the three variables: exit 2."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_PROCESS_ID": "0"}
    env.pop("JAX_COORDINATOR_ADDRESS", None)
    env.pop("JAX_NUM_PROCESSES", None)
    done = subprocess.run(
        [sys.executable, "-m", "fper_jax.train", *SWEEP, f"out={tmp_path / 'run'}"],
        cwd=local_cluster.REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "error: JAX_PROCESS_ID set but not JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES: a "
        "multi-host run needs all three of JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID"
    ]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("argv", "environ", "expected"),
    [
        ([], {}, 8),
        (["devices=0"], {}, 8),
        (["devices=3"], {}, 3),
        (["devices=3", "devices=1"], {}, 1),  # the last override wins, as in the CLI
        (["devices=64"], {}, 8),  # at most one per core; the CLI refuses more devices
        (["devices=x"], {}, 8),  # the CLI refuses it with its own message
        ([], {"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}, None),
        ([], {"XLA_FLAGS": "--xla_cpu_use_thunk_runtime=true"}, 8),
        ([], {"JAX_NUM_CPU_DEVICES": "5"}, None),
    ],
)
def test_cpu_devices_default_to_one_per_core(argv, environ, expected):
    assert distributed.cpu_devices(argv, environ, 8) == expected


def test_resume_keeps_the_folders_device_setting(tmp_path):
    """A folder from before run widths ran on one device in one batch: left alone."""
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "config.yaml").write_text(yaml.safe_dump({"devices": 0, "seeds": 2}))
    assert distributed.cpu_devices([f"resume={folder}"], {}, 4) is None
    (folder / "config.yaml").write_text(yaml.safe_dump({"devices": 0, "run_width": 1}))
    assert distributed.cpu_devices([f"resume={folder}", "devices=1"], {}, 4) == 4
    (folder / "config.yaml").write_text(yaml.safe_dump({"devices": 2, "run_width": 1}))
    assert distributed.cpu_devices([f"resume={folder}"], {}, 4) == 2
    assert distributed.cpu_devices([f"resume={tmp_path / 'none'}"], {}, 4) == 4


@given(st.integers(1, 512), st.integers(-3, 1024))
def test_cpu_devices_is_between_one_and_the_cores(n_cores, devices):
    n = distributed.cpu_devices([f"devices={devices}"], {}, n_cores)
    assert 1 <= n <= n_cores
    assert n == (min(devices, n_cores) if devices >= 1 else n_cores)
