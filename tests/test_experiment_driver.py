"""experiments/common.py: which run folders a sweep writes and which enter the statistics."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import common  # noqa: E402  (the experiment scripts import it as a sibling module)


def test_job_folders_one_folder_unless_grouped(tmp_path):
    assert common.job_folders(tmp_path, False, 0, 20, None) == [(tmp_path / "run", 0, 20)]
    assert common.job_folders(tmp_path, False, 10, 7, 5) == [
        (tmp_path / "run_seeds10-14", 10, 5),
        (tmp_path / "run_seeds15-16", 15, 2),
    ]


def test_job_folders_bridged_default_group_size(tmp_path):
    jobs = common.job_folders(tmp_path, True, 0, 12, None)
    assert [(f.name, s, n) for f, s, n in jobs] == [
        ("run_seeds0-4", 0, 5),
        ("run_seeds5-9", 5, 5),
        ("run_seeds10-11", 10, 2),
    ]
    assert common.job_folders(tmp_path, True, 0, 4, 10) == [(tmp_path / "run_seeds0-3", 0, 4)]


def _run_folder(path: Path, total_steps: int, last_step: int) -> Path:
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(f"total_steps: {total_steps}\n")
    (path / "summary.json").write_text("{}")
    rows = [f"per,1.0,0,{s},1.0,1.0,nan,ok" for s in range(5000, last_step + 1, 5000)]
    header = "variant,mu,seed,step,eval_return,train_return,loss,status"
    (path / "metrics.csv").write_text("\n".join([header, *rows]) + "\n")
    return path


def test_run_folders_pool_finished_groups_and_skip_set_aside(tmp_path):
    done_a = _run_folder(tmp_path / "run_seeds0-9", 20_000, 20_000)
    done_b = _run_folder(tmp_path / "run_seeds10-19", 20_000, 20_000)
    _run_folder(tmp_path / "run_seeds20-29", 20_000, 10_000)  # still running
    _run_folder(tmp_path / "run.incomplete-1", 20_000, 20_000)  # moved aside
    assert common.is_complete(done_a) and not common.is_complete(tmp_path / "run_seeds20-29")
    assert common.run_folders(tmp_path) == [done_a, done_b]


def test_run_folders_keep_a_lone_unfinished_folder(tmp_path):
    partial = _run_folder(tmp_path / "run", 20_000, 10_000)
    assert common.read_steps_done(partial) == 10_000
    assert common.run_folders(tmp_path) == [partial]


def test_timing_of_a_folder_moved_aside_leaves_the_totals(tmp_path):
    def record(folder, wall_s, device):
        fields = {"date": "d", "script": "s", "cli": "c", "steps_before": 0, "steps_after": 1}
        return {"folder": folder, "wall_s": wall_s, "devices": [device], **fields}

    common.append_timing(tmp_path, record("run", 100.0, "cpu:0 cpu"))
    common.append_timing(tmp_path, record("run_seeds0-9", 30.0, "cuda:0 H100"))
    common.append_timing(tmp_path, {"folder": "run_seeds0-9", "wall_s": None, "rc": None})
    common.relabel_timing(tmp_path, "run", "run.incomplete-1")
    summary = common.timing_summary(tmp_path)
    assert summary["wall_s_total"] == 30.0
    assert summary["devices"] == ["cuda:0 H100"]
    assert (summary["set_aside_commands"], summary["killed_commands"]) == (1, 1)


def test_sweep_option_runs_only_the_named_sweeps(tmp_path, monkeypatch):
    setting = common.Setting(
        key="task",
        settings=dict(env="cartpole", variant=["per"]),
        title="t",
        total_steps=1000,
        bridged=True,
        extra=(("mu", dict(env="cartpole", variant=["fper"], mu=[0.7])),),
    )
    started = []
    monkeypatch.setattr(common, "_train", lambda folder, *a: started.append(folder.name) or 0)

    def folders(*argv):
        started.clear()
        args = common.parse_args("d", ["--seeds", "10", *argv], [setting], "x")
        assert common.train_setting(setting, args, tmp_path, []) == 0
        return list(started)

    main = ["run_seeds0-4", "run_seeds5-9"]
    mu = ["run_mu_seeds0-4", "run_mu_seeds5-9"]
    assert folders() == main + mu
    assert folders("--sweep", "mu") == mu
    assert folders("--sweep", "main") == main
    assert folders("--sweep", "main", "--sweep", "mu") == main + mu
