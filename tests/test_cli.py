"""The CLI end to end on a tiny budget: run folder schema, kill + resume, bad input, divergence.

Every in-process run uses the same `TrainConfig`, so the compiled sweep is built once per
process (`fper_jax.train` caches it).
"""

import contextlib
import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from fper_jax import results, train
from fper_jax.cli_config import resolve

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
REPO = Path(__file__).resolve().parents[1]


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = train.main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted tiny run: (folder, stdout)."""
    folder = tmp_path_factory.mktemp("cli") / "reference"
    code, out, _ = run_main([*TINY, f"out={folder}"])
    assert code == 0
    return folder, out


def test_run_folder_schema(reference):
    folder, out = reference
    assert "per" in out and "fper_lp" in out and "final return" in out
    for name in ("config.yaml", "metrics.csv", "summary.json", "curves.png"):
        assert (folder / name).is_file(), name
    assert (folder / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (folder / "freshness.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "2000" in os.listdir(folder / "checkpoints")

    with open(folder / "metrics.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames) == results.METRICS_COLUMNS
    assert len(rows) == 4 * 10  # runs × evals
    assert {(r["variant"], r["mu"], r["seed"]) for r in rows} == {
        ("per", "1.0", "0"),
        ("per", "1.0", "1"),
        ("fper_lp", "0.9", "0"),
        ("fper_lp", "0.9", "1"),
    }
    assert [int(r["step"]) for r in rows[:10]] == list(range(200, 2001, 200))

    summary = json.loads((folder / "summary.json").read_text())
    assert set(summary) == {"env", "threshold", "runs", "variants", "execution"}
    assert summary["execution"]["update"] == "xla" and summary["execution"]["scan_unroll"] == 1
    assert summary["env"] == "cartpole" and summary["threshold"] == 300.0
    assert len(summary["runs"]) == 4
    for run in summary["runs"]:
        assert set(run) == {
            "variant",
            "mu",
            "seed",
            "final_return",
            "steps_to_threshold",
            "status",
            "diverged_at_step",
            "final_freshness",
            "nonfinite_td",
        }
        assert set(run["final_freshness"]) == set(results.FRESHNESS_COLUMNS)
        assert run["nonfinite_td"] == 0
        assert run["status"] == "ok" and run["diverged_at_step"] is None
    assert set(summary["variants"]) == {"per", "fper_lp"}
    for v in summary["variants"].values():
        assert {"median_steps_to_threshold", "mean_final_return", "std_final_return", "n"} <= set(v)
        assert v["n"] == 2

    config = (folder / "config.yaml").read_text()
    assert "total_steps: 2000" in config and "checkpoint_every: 200" in config


def test_sigkill_then_resume_matches_uninterrupted(reference, tmp_path):
    ref_folder, _ = reference
    folder = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fper_jax.train", *TINY, f"out={folder}"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 240
        ckpt = folder / "checkpoints"
        while not (ckpt.is_dir() and any(re.fullmatch(r"\d+", p) for p in os.listdir(ckpt))):
            assert proc.poll() is None, "trainer exited before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "finished before it could be killed"
    # the kill may land between the checkpoint and the metrics.csv written after it
    metrics = folder / "metrics.csv"
    assert not metrics.exists() or len(metrics.read_text().splitlines()) < 1 + 40

    code, _, _ = run_main([f"resume={folder}"])
    assert code == 0
    assert (folder / "metrics.csv").read_text() == (ref_folder / "metrics.csv").read_text()
    assert json.loads((folder / "summary.json").read_text()) == json.loads(
        (ref_folder / "summary.json").read_text()
    )


def test_resume_of_finished_run_changes_nothing(reference):
    folder, _ = reference
    before = (folder / "metrics.csv").read_text()
    assert run_main([f"resume={folder}"])[0] == 0
    assert (folder / "metrics.csv").read_text() == before


BAD = {
    "mu zero": ["mu=0"],
    "mu above one": ["mu=1.5"],
    "mu negative in list": ["mu=[0.9,-0.1]"],
    "mu not a number": ["mu=abc"],
    "mu list not numbers": ["mu=[0.9,abc]"],
    "unknown env": ["env=pong"],
    "empty gym id": ["env=gym:"],
    "unknown key": ["learning_rate=0.1"],
    "not key=value": ["cartpole"],
    "wrong type": ["seeds=two"],
    "float for int": ["total_steps=1.5"],
    "list for scalar": ["seeds=[1,2]"],
    "seeds zero": ["seeds=0"],
    "batch above capacity": ["batch_size=64", "capacity=32"],
    "total_steps zero": ["total_steps=0"],
    "total_steps negative": ["total_steps=-1000"],
    "total_steps not a multiple": ["total_steps=1500"],
    "malformed list": ["variant=[per,cer"],
    "empty value": ["variant="],
    "unknown variant": ["variant=[per,nope]"],
    "duplicate key": ["seeds=2", "seeds=3"],
    "bad checkpoint_every": ["checkpoint_every=1500"],
    "bad budget": ["budget=huge"],
    "negative lr": ["lr=-1"],
    "too many devices": ["devices=4096"],
    "resume with other keys": ["resume=somewhere", "seeds=2"],
    "negative host_workers": ["host_workers=-1"],
    "host_workers on a JAX env": ["host_workers=2"],
    "mjx_ls_iterations on cartpole": ["mjx_ls_iterations=8"],
    "zero mjx_ls_iterations": ["env=halfcheetah", "mjx_ls_iterations=0"],
    "unknown replay_kernels": ["replay_kernels=triton"],
    "resume missing folder": ["resume=does-not-exist"],
    "total_steps above int32": ["total_steps=3000000000", "eval_every=1000000000"],
    "capacity above int32": ["capacity=2147483648"],
    "threshold nan": ["threshold=nan"],
    "alpha above one": ["alpha=1e30"],
    "negative huber_delta": ["huber_delta=-1"],
    "out name too long": ["out=" + "x" * 300],
    "resume name too long": ["resume=" + "y" * 300],
    "capacity above the tree's limit": ["capacity=1000000000"],
    "sweep beyond memory": ["seeds=100000"],
    "evaluation beyond memory": ["eval_episodes=100000000"],
}


@pytest.mark.parametrize("argv", BAD.values(), ids=BAD.keys())
def test_bad_input_exits_2_with_one_line(argv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_main(argv)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    assert os.listdir(tmp_path) == []


def test_bad_input_names_value_and_allowed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = run_main(["mu=1.5"])[2]
    assert "1.5" in err and "(0, 1]" in err
    err = run_main(["env=pong"])[2]
    assert "pong" in err and "cartpole" in err and "gym:<gymnasium id>" in err
    err = run_main(["variant=nope"])[2]
    assert "nope" in err and "fper_lp" in err


def test_long_values_are_cut_and_home_is_expanded(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = run_main(["variant=" + "v" * 100_000])[2]
    assert len(err) < 400 and "... (100003 chars)" in err  # the word is the quoted value + ";"
    monkeypatch.setenv("HOME", str(tmp_path))
    assert str(resolve(["out=~/runs/a"]).out) == str(tmp_path / "runs" / "a")


def test_existing_out_without_resume(tmp_path):
    folder = tmp_path / "taken"
    folder.mkdir()
    (folder / "keep.txt").write_text("x")
    code, _, err = run_main([*TINY, f"out={folder}"])
    assert code == 2 and "resume=" in err and len(err.strip().splitlines()) == 1
    assert os.listdir(folder) == ["keep.txt"]


BRIDGED_TINY = [
    "env=gym:CartPole-v1",
    "hidden=[16,16]",
    "total_steps=600",
    "eval_every=200",
    "checkpoint_every=200",
    "capacity=300",
    "learning_starts=50",
    "eval_episodes=2",
    "seeds=2",
    "variant=[fper_lp]",
]


def test_bridged_run_resumes_with_new_episodes(tmp_path):
    """A bridged sweep interrupted after its first chunk resumes from the checkpoint: the
    agent, replay and step come back, only the host envs start new episodes."""
    folder = tmp_path / "bridged"
    plan = resolve([*BRIDGED_TINY, f"out={folder}"])
    init, run = train.build_sweep(plan)
    calls = []

    def run_then_interrupt(state, hps, n_steps):
        if calls:
            raise KeyboardInterrupt
        calls.append(n_steps)
        return run(state, hps, n_steps)

    with pytest.raises(KeyboardInterrupt):
        train.execute(plan, (init, run_then_interrupt), progress=False)
    assert "200" in os.listdir(folder / "checkpoints")
    first_rows = (folder / "metrics.csv").read_text()
    assert len(first_rows.splitlines()) == 1 + 2  # header + 2 runs × 1 evaluation

    plan = resolve([f"resume={folder}"])
    init, run = train.build_sweep(plan)
    resumed_from = []

    def run_recording(state, hps, n_steps):
        if not resumed_from:
            resumed_from.append(jax.device_get(state))
        return run(state, hps, n_steps)

    train.execute(plan, (init, run_recording), progress=False)
    start = resumed_from[0]
    assert start.step.tolist() == [200, 200]
    assert start.replay.size.tolist() == [200, 200]  # the buffer came back, not a fresh one
    assert start.agent.update_count.tolist() == [151, 151]  # one per step from step 50 to 200
    assert start.env_state.tick.tolist() == [0, 0]  # new episodes on a new pool generation
    assert start.episode_return.tolist() == [0.0, 0.0]

    with open(folder / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [200, 400, 600] * 2
    assert (folder / "metrics.csv").read_text().startswith(first_rows.splitlines()[0])
    first = {(r["seed"], r["step"]): r for r in csv.DictReader(io.StringIO(first_rows))}
    for r in rows:
        if r["step"] == "200":
            assert r == first[(r["seed"], "200")]  # rows before the checkpoint are kept
        assert r["status"] == "ok" and float(r["eval_return"]) > 0


def test_help_lists_every_key(capsys):
    assert train.main(["--help"]) == 0
    text = capsys.readouterr().out
    for key in ("env", "variant", "mu", "seed", "seeds", "total_steps", "eval_every"):
        assert re.search(rf"^  {key} ", text, re.M), key
    for key in ("batch_size", "capacity", "lr", "out", "resume", "checkpoint_every", "devices"):
        assert re.search(rf"^  {key} ", text, re.M), key


def test_default_budget_is_quick_on_cartpole_and_paper_on_request():
    quick = resolve(["env=cartpole"])
    assert quick.settings["budget"] == "quick" and quick.config.total_steps == 20_000
    paper = resolve(["budget=paper"])
    assert paper.config.total_steps == 50_000 and paper.settings["seeds"] == 5
    assert [s.variant for s in paper.specs[::5]] == ["per", "cer", "fper_lp"]
    grid = resolve(["variant=[per,fper]", "mu=[0.8,0.9]", "seeds=3", "seed=10"])
    assert [(s.variant, s.mu, s.seed) for s in grid.specs[:4]] == [
        ("per", 1.0, 10),
        ("per", 1.0, 11),
        ("per", 1.0, 12),
        ("fper", 0.8, 10),
    ]
    assert len(grid.specs) == 3 + 2 * 3


def test_diverged_run_is_reported_and_others_untouched(reference, tmp_path):
    ref_folder, _ = reference
    folder = tmp_path / "diverged"
    plan = resolve([*TINY, f"out={folder}"])
    bad = 1  # per, seed 1

    def poison(hps):
        lr = hps.agent.lr.at[bad].set(jnp.nan)
        return hps.replace(agent=hps.agent.replace(lr=lr))

    summary = train.execute(plan, transform_hparams=poison, progress=False)
    runs = summary["runs"]
    assert runs[bad]["status"] == "diverged"
    assert runs[bad]["diverged_at_step"] == 200  # the first eval after learning starts
    assert [r["status"] for i, r in enumerate(runs) if i != bad] == ["ok"] * 3
    assert summary["variants"]["per"]["n_diverged"] == 1
    # its NaN |δ| never reached the buffer's tree: the buffer counted and ignored them
    assert runs[bad]["nonfinite_td"] > 0
    assert [r["nonfinite_td"] for i, r in enumerate(runs) if i != bad] == [0] * 3

    ref_rows = (ref_folder / "metrics.csv").read_text().splitlines()
    rows = (folder / "metrics.csv").read_text().splitlines()
    assert rows[0] == ref_rows[0]
    bad_rows = [r for r in rows[1:] if r.startswith("per,1.0,1,")]
    assert len(bad_rows) == 10 and all(r.endswith(",diverged") for r in bad_rows)
    others = [r for r in rows[1:] if not r.startswith("per,1.0,1,")]
    assert others == [r for r in ref_rows[1:] if not r.startswith("per,1.0,1,")]


def test_host_workers_change_speed_not_results(tmp_path):
    """The same bridged sweep with its host envs in a worker process (one per pool; the split
    over several workers is tested in tests/envs) writes the same metrics, row for row;
    resume= accepts host_workers (a speed key) and nothing else."""
    argv = [a for a in BRIDGED_TINY if not a.startswith(("total_steps=", "checkpoint_every="))]
    argv += ["total_steps=200", "checkpoint_every=200"]
    in_process, in_workers = tmp_path / "in_process", tmp_path / "in_workers"
    assert run_main([*argv, f"out={in_process}"])[0] == 0
    assert run_main([*argv, "host_workers=1", f"out={in_workers}"])[0] == 0
    rows = (in_process / "metrics.csv").read_text()
    assert rows == (in_workers / "metrics.csv").read_text()
    assert len(rows.splitlines()) == 1 + 2  # header + 2 runs × 1 evaluation
    assert float(rows.splitlines()[1].split(",")[-4]) > 0  # an eval return was measured
    assert resolve([f"resume={in_workers}"]).config.host_workers == 1
    assert resolve([f"resume={in_workers}", "host_workers=3"]).config.host_workers == 3
