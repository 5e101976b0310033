"""The CLI's persistent compilation cache: a second launch compiles nothing, traces nothing
(the program cache) and gives the same metrics, and a corrupt entry never stops a run."""

import os
import subprocess
import sys
from pathlib import Path

ARGS = [
    "env=cartpole",
    "variant=per",
    "seeds=1",
    "total_steps=200",
    "eval_every=100",
    "eval_episodes=1",
    "hidden=[8]",
    "capacity=100",
    "learning_starts=50",
]


def _train(tmp_path: Path, out: str, cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    argv = [*ARGS, f"out={tmp_path / out}", f"compile_cache={cache}"]
    done = subprocess.run(
        [sys.executable, "-m", "fper_jax.train", *argv],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _entries(cache: Path) -> dict[str, int]:
    return {p.name: p.stat().st_size for p in cache.rglob("*") if p.is_file()}


def test_second_launch_hits_the_cache_and_a_corrupt_entry_is_recompiled(tmp_path):
    cache = tmp_path / "cache"
    first = _train(tmp_path, "a", cache)
    written = _entries(cache)
    assert written, "the first launch wrote no cache entries"
    assert "compile cache:" not in first.stderr
    assert "program cache: 0 loaded, 4 traced, 0 unreadable" in first.stderr
    # init, train_steps, finish_block, evaluate
    assert len(list((cache / "programs").glob("*.bin"))) == 4

    second = _train(tmp_path, "b", cache)
    assert _entries(cache) == written  # nothing new compiled, nothing rewritten
    assert "programs loaded" in second.stderr
    assert "program cache: 4 loaded, 0 traced, 0 unreadable" in second.stderr  # no tracing
    metrics = (tmp_path / "a" / "metrics.csv").read_bytes()
    assert (tmp_path / "b" / "metrics.csv").read_bytes() == metrics

    for name, size in written.items():  # truncate every entry
        path = next(cache.rglob(name))
        path.write_bytes(path.read_bytes()[: size // 2])
    third = _train(tmp_path, "c", cache)
    assert (tmp_path / "c" / "metrics.csv").read_bytes() == metrics
    assert "Traceback" not in third.stderr and "Warning" not in third.stderr
    assert "unreadable entries replaced" in third.stderr
    assert "program cache: 0 loaded, 4 traced, 4 unreadable" in third.stderr
    rewritten = _entries(cache)  # each bad entry rewritten whole (sizes vary by a few bytes)
    assert set(rewritten) == set(written)
    assert all(rewritten[name] > 0.9 * size for name, size in written.items())
    fourth = _train(tmp_path, "d", cache)
    assert "entries replaced" not in fourth.stderr and "programs loaded" in fourth.stderr
    assert "program cache: 4 loaded, 0 traced, 0 unreadable" in fourth.stderr
    assert (tmp_path / "d" / "metrics.csv").read_bytes() == metrics


def test_a_program_from_jax_cache_is_not_stored_again(tmp_path):
    """Programs that JAX's cache supplies (their program-cache entries gone: another package
    version, say) run but are not stored: XLA:CPU cannot re-serialize a loaded executable
    whole, and the next launch would fail ("Function ... not found")."""
    cache = tmp_path / "cache"
    _train(tmp_path, "a", cache)
    for entry in (cache / "programs").glob("*.bin"):
        entry.unlink()
    second = _train(tmp_path, "b", cache)
    assert "programs loaded" in second.stderr  # from JAX's cache
    assert "program cache: 0 loaded, 4 traced, 0 unreadable" in second.stderr
    assert not list((cache / "programs").glob("*.bin"))
    third = _train(tmp_path, "c", cache)
    assert "program cache: 0 loaded, 4 traced, 0 unreadable" in third.stderr
    metrics = (tmp_path / "a" / "metrics.csv").read_bytes()
    assert (tmp_path / "b" / "metrics.csv").read_bytes() == metrics
    assert (tmp_path / "c" / "metrics.csv").read_bytes() == metrics


def test_an_unwritable_cache_folder_named_explicitly_is_a_usage_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "fper_jax.train",
            *ARGS,
            f"out={tmp_path / 'a'}",
            f"compile_cache={blocker / 'sub'}",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("error: compile_cache: compile cache folder")
    assert lines[-1].endswith("is not writable (Not a directory); pass another folder or none")
    assert not (tmp_path / "a").exists()
