"""The host side of the gymnasium bridge: plain gymnasium envs, in this process or in workers.

`LocalEnvs` steps its envs one after another in the calling process. `ProcessEnvs` spreads them
over worker processes (slot ``s`` lives in worker ``s % workers``) that step their shares at the
same time, for hosts with cores to spare: gymnasium's MuJoCo envs cost ~50-300 µs per step in
Python, so a sweep of many runs is bound by that loop. Both give the same observations, rewards
and flags for the same seeds and actions: each env is made, seeded and reset the same way
wherever it lives.

Workers start with multiprocessing's "spawn" method (forking a process that runs JAX's threads
is unsafe), so, as with any multiprocessing code, a script that makes a worker-backed env must
guard its entry point with ``if __name__ == "__main__":``.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import traceback
import weakref
from collections.abc import Sequence
from typing import Any

import numpy as np


def make_host_env(env_id: str, make_kwargs: dict[str, Any]):
    """``gymnasium.make(env_id)``; an id that cannot be made is a one-line ValueError."""
    import gymnasium as gym

    try:
        return gym.make(env_id, disable_env_checker=True, **make_kwargs)
    except (gym.error.Error, ImportError, ModuleNotFoundError) as error:
        first_line = (str(error).strip().splitlines() or [""])[0]
        raise ValueError(
            f"gymnasium id {env_id!r} cannot be made: {type(error).__name__}: {first_line}"
        ) from None


def reset_envs(envs: Sequence[Any], seeds: np.ndarray, obs_shape: tuple[int, ...]) -> np.ndarray:
    """Resets env i with seed i. Returns obs [n, *obs_shape] float32."""
    obs = np.empty((len(envs), *obs_shape), np.float32)
    for row, (env, seed) in enumerate(zip(envs, seeds, strict=True)):
        obs[row] = env.reset(seed=int(seed))[0]
    return obs


def step_envs(
    envs: Sequence[Any], actions: np.ndarray, obs_shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps env i with action i, resetting (unseeded) an env whose episode ended.

    Returns:
      obs_pair [n, 2, *obs_shape] float32 (next obs after any reset, the step's own obs),
      reward [n] float32, ended [n, 2] int32 (terminated, truncated and not terminated).
    """
    n = len(envs)
    obs_pair = np.empty((n, 2, *obs_shape), np.float32)
    reward = np.empty(n, np.float32)
    ended = np.zeros((n, 2), np.int32)
    for row, env in enumerate(envs):
        step_obs, step_reward, terminated, truncated, _ = env.step(actions[row])
        obs_pair[row, 1] = step_obs
        reward[row] = step_reward
        if terminated:
            ended[row, 0] = 1
            step_obs = env.reset()[0]
        elif truncated:
            ended[row, 1] = 1
            step_obs = env.reset()[0]
        obs_pair[row, 0] = step_obs
    return obs_pair, reward, ended


class LocalEnvs:
    """Envs stepped one after another in this process; env ``s`` serves slot ``s``."""

    def __init__(self, env_id: str, make_kwargs: dict[str, Any], obs_shape, first_env=None):
        self.env_id, self.make_kwargs, self.obs_shape = env_id, make_kwargs, tuple(obs_shape)
        self.envs = [] if first_env is None else [first_env]

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Resets slots ``0 .. len(seeds) - 1`` (made as needed). Returns obs [n, *obs]."""
        while len(self.envs) < len(seeds):
            self.envs.append(make_host_env(self.env_id, self.make_kwargs))
        return reset_envs(self.envs[: len(seeds)], seeds, self.obs_shape)

    def step(self, slots: np.ndarray, actions: np.ndarray):
        """Steps the envs of ``slots`` [n]; returns `step_envs`'s arrays in that order."""
        return step_envs([self.envs[s] for s in slots], actions, self.obs_shape)


def _serve(conn, env_id: str, make_kwargs: dict[str, Any], obs_shape: tuple[int, ...]) -> None:
    """A worker's loop over its own `LocalEnvs`: ("reset", seeds) / ("step", local indices,
    actions) / ("close",)."""
    envs = LocalEnvs(env_id, make_kwargs, obs_shape)
    while True:
        request = conn.recv()
        if request[0] == "close":
            conn.close()
            return
        try:
            reply = envs.reset(request[1]) if request[0] == "reset" else envs.step(*request[1:])
            conn.send(("ok", reply))
        except Exception:  # sent back and raised in the parent, with the worker's traceback
            conn.send(("error", traceback.format_exc()))


def _shutdown(conns, processes) -> None:
    for conn in conns:
        with contextlib.suppress(OSError, ValueError):  # a worker that already died
            conn.send(("close",))
    for process in processes:
        process.join(timeout=5)
        if process.is_alive():
            process.terminate()


class ProcessEnvs:
    """Envs spread over ``workers`` processes that step their shares of a batch in parallel.

    Slot ``s`` lives in worker ``s % workers`` (as its env ``s // workers``); a step sends each
    worker its rows, then collects the replies, so the workers run at the same time.
    """

    def __init__(self, env_id: str, make_kwargs: dict[str, Any], obs_shape, workers: int):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an int >= 1, got {workers!r}")
        self.env_id, self.obs_shape, self.workers = env_id, tuple(obs_shape), workers
        context = multiprocessing.get_context("spawn")
        self._conns, self.processes = [], []
        for _ in range(workers):
            parent_end, child_end = context.Pipe()
            process = context.Process(
                target=_serve,
                args=(child_end, env_id, make_kwargs, self.obs_shape),
                daemon=True,
                name=f"fper_jax host env {env_id}",
            )
            process.start()
            child_end.close()
            self._conns.append(parent_end)
            self.processes.append(process)
        self._close = weakref.finalize(self, _shutdown, self._conns, self.processes)

    def close(self) -> None:
        """Stops the workers (also done when the object is collected or at exit)."""
        self._close()

    def _exchange(self, requests: dict[int, tuple]) -> dict[int, Any]:
        for worker, request in requests.items():
            self._conns[worker].send(request)
        replies = {}
        for worker in requests:
            try:
                status, reply = self._conns[worker].recv()
            except EOFError:
                raise RuntimeError(f"{self.env_id}: host env worker {worker} died") from None
            if status == "error":
                raise RuntimeError(f"{self.env_id}: host env worker {worker} failed:\n{reply}")
            replies[worker] = reply
        return replies

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Resets slots ``0 .. len(seeds) - 1`` (made as needed). Returns obs [n, *obs]."""
        n = len(seeds)
        requests = {w: ("reset", seeds[w :: self.workers]) for w in range(min(n, self.workers))}
        obs = np.empty((n, *self.obs_shape), np.float32)
        for worker, worker_obs in self._exchange(requests).items():
            obs[worker :: self.workers] = worker_obs
        return obs

    def step(self, slots: np.ndarray, actions: np.ndarray):
        """Steps the envs of ``slots`` [n]; returns `step_envs`'s arrays in that order."""
        owner = slots % self.workers
        rows = {w: np.flatnonzero(owner == w) for w in np.unique(owner).tolist()}
        requests = {w: ("step", slots[r] // self.workers, actions[r]) for w, r in rows.items()}
        n = len(slots)
        obs_pair = np.empty((n, 2, *self.obs_shape), np.float32)
        reward = np.empty(n, np.float32)
        ended = np.empty((n, 2), np.int32)
        for worker, (w_obs_pair, w_reward, w_ended) in self._exchange(requests).items():
            obs_pair[rows[worker]] = w_obs_pair
            reward[rows[worker]] = w_reward
            ended[rows[worker]] = w_ended
        return obs_pair, reward, ended
