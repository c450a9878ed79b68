"""Vectorized evaluation: episodes from fixed init states, stepped in lockstep, one policy call per step.

The protocol is LIBERO's (``libero/lifelong/metric.py``): every episode starts from one fixed
init state, ``settle_steps`` no-op actions let objects settle (not counted, no policy call), and the
episode ends at the first success or after ``max_steps`` policy steps. Unlike LIBERO, an env that
has finished stops stepping, and a free env picks up the next pending episode at once, so more
episodes than envs need no extra rounds.

Envs run either in this process (``n_workers=0``: one env, episodes one after another) or in
persistent worker processes (spawn) that are reused across calls and closed without LIBERO's
slow teardown. Both paths share the same reset/step code, so they give identical episodes.
"""

from __future__ import annotations

import atexit
import hashlib
import multiprocessing as mp
import pickle
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from spread.benchmarks.base import ACTION_DIM
from spread.signals import StoppedBySignal

# How long one reset or step may take in a worker before it is declared hung.
WORKER_TIMEOUT_S = 300.0

PolicyFn = Callable[[dict], np.ndarray]


class EvaluationError(RuntimeError):
    """An env failed during evaluation; the message names the benchmark, task and init state."""


@dataclass
class EvalResult:
    task_index: int
    init_state_ids: list[int]
    successes: list[bool]  # per episode, in the order of init_state_ids
    lengths: list[int]  # policy steps each episode took (success step, or max_steps)
    steps: int  # batched policy calls made (lockstep steps)
    wall_s: float
    videos: dict[int, np.ndarray] = field(default_factory=dict)  # episode -> (T, H, W, 3) agentview

    @property
    def n_episodes(self) -> int:
        return len(self.successes)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    @property
    def episodes_per_s(self) -> float:
        return self.n_episodes / self.wall_s if self.wall_s > 0 else float("inf")


# ------------------------------------------------------------------ the env side (shared by both paths)


ENV_STREAM, POLICY_STREAM = 0, 1


def episode_seed(seed: int, init_id: int, stream: int = ENV_STREAM) -> int:
    """The seed of one episode's env reset (``ENV_STREAM``) or action draws (``POLICY_STREAM``).

    It depends on the evaluation's seed and the init state only, so an episode is the same
    whichever env runs it, in any order, beside any number of other episodes.
    """
    entropy = [seed, init_id] if stream == ENV_STREAM else [seed, init_id, stream]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def _reset_episode(env, init_id: int, settle_steps: int, seed: int) -> dict:
    obs, _ = env.reset(seed=episode_seed(seed, init_id), options={"init_state": init_id})
    no_op = np.zeros(ACTION_DIM, dtype=np.float32)  # LIBERO's settle action: all zeros
    for _ in range(settle_steps):
        obs, *_ = env.step(no_op)
    return obs


def _step_episode(env, action: np.ndarray) -> tuple[dict, bool, bool]:
    obs, _, terminated, truncated, info = env.step(action)
    return obs, bool(info.get("success", False)), bool(terminated or truncated)


def _make_env(bench, task_index: int, image_size: int, env_kwargs: Mapping):
    return bench.make_env(task_index, image_size=image_size, **dict(env_kwargs))


def _close_env(env) -> None:
    try:
        env.close()
    except Exception:  # closing a broken env must not hide the error that broke it
        pass


def _worker_main(conn) -> None:
    """A worker process: builds envs on request and answers reset/step commands."""
    # Ctrl-C in a terminal reaches the whole process group; the parent decides when workers stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env, env_key = None, None
    while True:
        try:
            command, payload = conn.recv()
        except (EOFError, KeyboardInterrupt):
            break
        if command == "close":
            break
        try:
            if command == "make":
                key, bench_blob, task_index, image_size, env_kwargs = payload
                if key != env_key:
                    if env is not None:
                        _close_env(env)
                    env, env_key = None, None
                    env = _make_env(pickle.loads(bench_blob), task_index, image_size, env_kwargs)
                    env_key = key
                conn.send(("ok", None))
            elif command == "reset":
                conn.send(("ok", _reset_episode(env, *payload)))
            elif command == "step":
                conn.send(("ok", _step_episode(env, payload)))
            else:
                raise ValueError(f"unknown worker command {command!r}")
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    if env is not None:
        _close_env(env)
    conn.close()


class _WorkerDied(Exception):
    pass


class _Worker:
    """The parent's handle on one worker process."""

    def __init__(self, ctx):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        self.process.start()
        child.close()  # so that a dead worker shows up as EOF here
        self.env_key = None
        self.answered = False

    def _died(self) -> _WorkerDied:
        self.process.join(2.0)  # the pipe closes a moment before the exit code is known
        hint = ""
        if not self.answered:
            hint = (
                " before its first answer (if the main script starts evaluation at import time, guard "
                "it with `if __name__ == '__main__':`; spawned workers re-import the main module)"
            )
        return _WorkerDied(f"worker process died (exit code {self.process.exitcode}){hint}")

    def alive(self) -> bool:
        return self.process.is_alive()

    def send(self, command: str, payload=None) -> None:
        try:
            self.conn.send((command, payload))
        except (BrokenPipeError, ConnectionResetError, OSError):
            raise self._died() from None

    def receive(self, timeout_s: float = WORKER_TIMEOUT_S):
        deadline = time.monotonic() + timeout_s
        while not self.conn.poll(0.5):
            if not self.process.is_alive() and not self.conn.poll(0):
                raise self._died()
            if time.monotonic() > deadline:
                self.kill()
                raise _WorkerDied(f"worker did not answer within {timeout_s:.0f} s (killed)")
        try:
            status, value = self.conn.recv()
        except (EOFError, ConnectionResetError, OSError):
            raise self._died() from None
        self.answered = True
        if status == "error":
            raise EvaluationError(value)
        return value

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.conn.send(("close", None))
            except OSError:
                pass

    def join_or_kill(self, timeout_s: float) -> None:
        self.process.join(timeout_s)
        self.kill()
        self.conn.close()

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
            self.process.join(1.0)


class EnvPool:
    """Persistent worker processes (spawn), reused across ``evaluate`` calls.

    A worker keeps its env between calls for the same (benchmark, task, image size), so repeated
    evaluations of a task (e.g. every few epochs) pay for env construction once.
    """

    def __init__(self):
        self._ctx = mp.get_context("spawn")
        self._workers: list[_Worker] = []

    def acquire(self, n: int) -> list[_Worker]:
        self._workers = [w for w in self._workers if w.alive()]
        while len(self._workers) < n:
            self._workers.append(_Worker(self._ctx))
        return self._workers[:n]

    @property
    def size(self) -> int:
        return len(self._workers)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop all workers: ask nicely, wait a moment, then kill (never LIBERO's 30 s wait)."""
        for worker in self._workers:
            worker.close()
        deadline = time.monotonic() + timeout_s
        for worker in self._workers:
            worker.join_or_kill(max(0.0, deadline - time.monotonic()))
        self._workers = []


_shared_pool: EnvPool | None = None


def shared_pool() -> EnvPool:
    """The process-wide pool ``evaluate`` uses unless given one; closed at interpreter exit."""
    global _shared_pool
    if _shared_pool is None:
        _shared_pool = EnvPool()
    return _shared_pool


def close_shared_pool() -> None:
    """Stop the shared worker pool and close the cached in-process env."""
    global _shared_pool
    _drop_local_env()
    if _shared_pool is not None:
        _shared_pool.close()
        _shared_pool = None


atexit.register(close_shared_pool)


class _LastLocalEnv:
    """The in-process path keeps its last env too (building one can take seconds, e.g. LIBERO's)."""

    key: str | None = None
    env = None


def local_env(bench, task_index: int, image_size: int, env_kwargs: Mapping) -> tuple:
    """(env, cached): the cached env for these settings, or a new one (cached if the bench pickles)."""
    try:
        key = _bench_key(pickle.dumps(bench), task_index, image_size, env_kwargs)
    except (pickle.PicklingError, AttributeError, TypeError):
        return _make_env(bench, task_index, image_size, env_kwargs), False  # unkeyable: do not cache
    if _LastLocalEnv.env is not None and _LastLocalEnv.key == key:
        return _LastLocalEnv.env, True
    _drop_local_env()
    _LastLocalEnv.env = _make_env(bench, task_index, image_size, env_kwargs)
    _LastLocalEnv.key = key
    return _LastLocalEnv.env, True


def _drop_local_env() -> None:
    if _LastLocalEnv.env is not None:
        env, _LastLocalEnv.env, _LastLocalEnv.key = _LastLocalEnv.env, None, None
        _close_env(env)


# ------------------------------------------------------------------ slots: one env each, two backends


class _LocalSlot:
    def __init__(self, env):
        self.env = env
        self._result = None

    def start_reset(self, init_id: int, settle_steps: int, seed: int) -> None:
        self._result = (_reset_episode, (self.env, init_id, settle_steps, seed))

    def start_step(self, action: np.ndarray) -> None:
        self._result = (_step_episode, (self.env, action))

    def result(self):
        function, args = self._result
        return function(*args)


class _RemoteSlot:
    def __init__(self, worker: _Worker):
        self.worker = worker

    def start_make(self, make_args: tuple) -> None:
        self.worker.send("make", make_args)

    def start_reset(self, init_id: int, settle_steps: int, seed: int) -> None:
        self.worker.send("reset", (init_id, settle_steps, seed))

    def start_step(self, action: np.ndarray) -> None:
        self.worker.send("step", action)

    def result(self):
        return self.worker.receive()


def _bench_key(bench_blob: bytes, task_index: int, image_size: int, env_kwargs: Mapping) -> tuple:
    return (hashlib.sha1(bench_blob).hexdigest(), task_index, image_size, repr(sorted(env_kwargs.items())))


# ------------------------------------------------------------------ the driver


def _check_actions(actions, n: int) -> np.ndarray:
    if hasattr(actions, "detach"):  # a torch tensor
        actions = actions.detach().cpu().numpy()
    actions = np.asarray(actions, dtype=np.float32)
    if actions.shape != (n, ACTION_DIM):
        raise ValueError(
            f"policy returned actions of shape {actions.shape}; expected ({n}, {ACTION_DIM}) for {n} envs"
        )
    if not np.all(np.isfinite(actions)):
        raise ValueError("policy returned NaN or infinite actions")
    return actions


def _stack_obs(observations: Sequence[dict]) -> dict[str, np.ndarray]:
    keys = observations[0].keys()
    return {key: np.stack([np.asarray(obs[key]) for obs in observations]) for key in keys}


def evaluate(
    policy_fn: PolicyFn,
    bench,
    task_index: int,
    init_state_ids: Iterable[int] | None = None,
    n_workers: int = 0,
    image_size: int = 128,
    max_steps: int | None = None,
    settle_steps: int | None = None,
    *,
    n_episodes: int = 20,
    seed: int = 0,
    video_episodes: Iterable[int] = (),
    video_size: int | None = None,
    env_kwargs: Mapping | None = None,
    pool: EnvPool | None = None,
) -> EvalResult:
    """Roll out ``policy_fn`` on task ``task_index`` once from each init state; return the successes.

    ``policy_fn(obs_batch) -> (n, 7)`` is called once per lockstep step with the n running
    episodes: ``obs_batch`` maps each observation key to an array stacked over episodes, plus
    ``episode`` (n,) (index of the episode in ``init_state_ids``), ``init_state`` (n,) (its init
    state) and ``step`` (n,) (0 at an episode's first call), so a stateful policy can keep
    per-episode histories. If it has a ``reset()`` method, that is called first.
    ``init_state_ids`` defaults to the first
    ``n_episodes`` evaluation init states (LIBERO: 20); ``max_steps`` / ``settle_steps`` default to
    the benchmark's. ``video_episodes`` lists episodes whose agentview frames to return (upright),
    rendered at ``video_size`` px where the benchmark can (``bench.video_env_kwargs``), else at
    ``image_size``; the policy's observations are the same either way.
    """
    started = time.perf_counter()
    task = bench.task(task_index)
    init_ids, max_steps, settle_steps = _episode_plan(
        bench, task_index, init_state_ids, n_episodes, max_steps, settle_steps, n_workers
    )
    video_episodes = list(video_episodes)
    env_kwargs = dict(env_kwargs or {})
    if video_episodes and video_size is not None:
        env_kwargs.update(bench.video_env_kwargs(video_size))

    def where(episode: int | None) -> str:
        text = f"{bench.name} task {task_index} ({task.name})"
        return text if episode is None else f"{text}, init state {init_ids[episode]} (episode {episode})"

    in_process, cached = None, False
    if n_workers == 0:
        in_process, cached = local_env(bench, task_index, image_size, env_kwargs)
        slots: list = [_LocalSlot(in_process)]
    else:
        n_slots = min(n_workers, len(init_ids))
        slots = _remote_slots(bench, task_index, image_size, env_kwargs, n_slots, pool, where)
    if hasattr(policy_fn, "reset"):
        policy_fn.reset()
    flip = getattr(bench, "image_convention", "upright") == "flipped"
    episodes = _Episodes(init_ids, video_episodes, flip)
    try:
        calls = _run_lockstep(policy_fn, slots, episodes, settle_steps, max_steps, seed, where)
    except BaseException as exc:
        if in_process is not None and cached:
            _drop_local_env()  # an env that failed (or was interrupted) mid-episode is not reused
            cached = False
        if (not isinstance(exc, Exception) or isinstance(exc, StoppedBySignal)) and in_process is None:
            # interrupted (Ctrl-C, a stop signal) while commands may be in flight: answers could be
            # left in the pipes, so these workers cannot be trusted by the next call
            for slot in slots:
                slot.worker.kill()
        raise
    finally:
        if in_process is not None and not cached:
            _close_env(in_process)
    return EvalResult(
        task_index=task_index,
        init_state_ids=init_ids,
        successes=episodes.successes,
        lengths=episodes.lengths,
        steps=calls,
        wall_s=time.perf_counter() - started,
        videos={e: np.stack(frames) for e, frames in episodes.videos.items() if frames},
    )


def _episode_plan(
    bench, task_index: int, init_state_ids, n_episodes: int, max_steps, settle_steps, n_workers: int
) -> tuple[list[int], int, int]:
    """The init states to run (checked against the task's) and the episode budget, or a ValueError."""
    n_init = len(bench.init_states(task_index))
    if init_state_ids is None:
        init_state_ids = range(min(n_episodes, n_init))
    init_ids = [int(i) for i in init_state_ids]
    if not init_ids:
        raise ValueError("no init states to evaluate")
    bad = [i for i in init_ids if not 0 <= i < n_init]
    if bad:
        raise ValueError(f"{bench.name} task {task_index} has init states 0..{n_init - 1}; got {bad}")
    max_steps = int(bench.max_steps if max_steps is None else max_steps)
    settle_steps = int(bench.settle_steps if settle_steps is None else settle_steps)
    if max_steps < 1 or settle_steps < 0 or n_workers < 0:
        raise ValueError(
            f"need max_steps >= 1, settle_steps >= 0, n_workers >= 0; got "
            f"{max_steps}, {settle_steps}, {n_workers}"
        )
    return init_ids, max_steps, settle_steps


def _remote_slots(bench, task_index, image_size, env_kwargs, n_slots, pool, where) -> list:
    """Pool workers holding this task's env (built where a worker holds another one)."""
    blob = pickle.dumps(bench)
    key = _bench_key(blob, task_index, image_size, env_kwargs)
    workers = (pool or shared_pool()).acquire(n_slots)
    slots = [_RemoteSlot(w) for w in workers]
    stale = [slot for slot in slots if slot.worker.env_key != key]
    make_args = (key, blob, task_index, image_size, env_kwargs)
    _run_on(stale, [None] * len(stale), where, "make env", lambda slot, _: slot.start_make(make_args))
    for slot in stale:
        slot.worker.env_key = key
    return slots


class _Episodes:
    """Per-episode outcomes of one evaluation: success, length, and the frames of filmed episodes."""

    def __init__(self, init_ids: list[int], video_episodes: Iterable[int], flip: bool):
        self.init_ids, self.flip = init_ids, flip
        self.successes = [False] * len(init_ids)
        self.lengths = [0] * len(init_ids)
        self.videos: dict[int, list[np.ndarray]] = {
            e: [] for e in set(video_episodes) if 0 <= e < len(init_ids)
        }

    def record_frame(self, episode: int, obs: dict) -> None:
        if episode not in self.videos:
            return
        if "video_rgb" in obs:  # the film camera (always upright)
            self.videos[episode].append(np.asarray(obs["video_rgb"]))
        elif "agentview_rgb" in obs:
            frame = np.asarray(obs["agentview_rgb"])
            self.videos[episode].append(frame[::-1].copy() if self.flip else frame)


def _run_lockstep(policy_fn, slots, episodes: _Episodes, settle_steps, max_steps, seed, where) -> int:
    """Run every episode, one per slot at a time, all running ones stepped together; the policy calls."""
    init_ids = episodes.init_ids
    pending = deque(range(len(init_ids)))
    running: list[int | None] = [None] * len(slots)  # episode per slot
    observations: list[dict | None] = [None] * len(slots)
    calls = 0
    while True:
        # give every free slot the next pending episode; resets run in parallel
        starting = [i for i, ep in enumerate(running) if ep is None][: len(pending)]
        for i in starting:
            running[i] = pending.popleft()
        reset_obs = _run_on(
            [slots[i] for i in starting],
            [running[i] for i in starting],
            where,
            "reset",
            lambda slot, ep: slot.start_reset(init_ids[ep], settle_steps, seed),
        )
        for i, obs in zip(starting, reset_obs):
            observations[i] = obs
            episodes.record_frame(running[i], obs)
        active = [i for i, ep in enumerate(running) if ep is not None]
        if not active:
            return calls
        batch = _stack_obs([observations[i] for i in active])
        batch["episode"] = np.array([running[i] for i in active], dtype=np.int64)
        batch["step"] = np.array([episodes.lengths[running[i]] for i in active], dtype=np.int64)
        batch["init_state"] = np.array([init_ids[running[i]] for i in active], dtype=np.int64)
        actions = _check_actions(policy_fn(batch), len(active))
        calls += 1
        action_of = {running[i]: action for i, action in zip(active, actions)}
        outcomes = _run_on(
            [slots[i] for i in active],
            [running[i] for i in active],
            where,
            "step",
            lambda slot, ep, action_of=action_of: slot.start_step(action_of[ep]),
        )
        for i, (obs, success, done) in zip(active, outcomes):
            episode = running[i]
            observations[i] = obs
            episodes.lengths[episode] += 1
            episodes.record_frame(episode, obs)
            if success or done or episodes.lengths[episode] >= max_steps:
                episodes.successes[episode] = success
                running[i] = None


def _run_on(slots, episodes, where: Callable[[int | None], str], what: str, start: Callable) -> list:
    """``start(slot, episode)`` on every slot, then collect every answer (in slot order).

    Every started slot is drained even after a failure, so no stale answer is left in a pipe; the
    first failure is raised as an ``EvaluationError`` naming the task and init state.
    """
    error: EvaluationError | None = None
    started = []
    for slot, episode in zip(slots, episodes):
        try:
            start(slot, episode)
            started.append((slot, episode))
        except StoppedBySignal:  # a stop, not the env's failure: no draining, the caller kills them
            raise
        except Exception as exc:
            error = error or EvaluationError(f"{where(episode)}: {what} failed: {_describe(exc)}")
    values = []
    for slot, episode in started:
        try:
            values.append(slot.result())
        except StoppedBySignal:
            raise
        except Exception as exc:
            error = error or EvaluationError(f"{where(episode)}: {what} failed: {_describe(exc)}")
            if isinstance(slot, _RemoteSlot):
                slot.worker.env_key = None  # rebuild that env next time
    if error is not None:
        raise error
    return values


def _describe(exc: Exception) -> str:
    return str(exc) if isinstance(exc, (EvaluationError, _WorkerDied)) else f"{type(exc).__name__}: {exc}"
