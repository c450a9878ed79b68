"""`spread record`: record scripted expert demonstrations into LIBERO-format HDF5 files.

For each task, the benchmark's scripted expert (``bench.expert(k)``) is rolled out from the
task's *demonstration* init states (``env.reset(options={"init_state": i, "split": "demo"})``, a
stream disjoint from the evaluation init states), and only successful episodes are kept, in
``OUT/<task_name>_demo.hdf5``.

Attempt ``i`` of a task always uses demo init state ``i`` and an RNG seeded by (seed, task, i),
so a recording is reproducible and a resumed one yields the same file as an uninterrupted one.
Resuming: a finished, valid file is skipped; a ``.partial`` file continues after its last
complete demo (each demo stores the ``attempt`` it came from); an unreadable partial is
discarded with a warning; a finished file with fewer demos than asked for is extended.

One process records a file at a time: ``record_task`` holds an ``fcntl`` lock on
``<task_name>_demo.hdf5.lock`` beside it, so a second recorder of the same file (a second run
sharing the demo cache) says once that it waits, and then reuses the file the first one finished.
A complete file is used without the lock, so a finished dataset may be read-only.

A full disk: the writer allocates a demo's room before HDF5 writes it (``DemoWriter``), so a disk
without it is one ``DiskFullError`` naming the partial file, which keeps every finished demo; the
same command resumes from them once there is room.

Stopping: under ``spread record``, SIGINT / SIGTERM stop every recording process after the demo
it is on (``RecordingStopped``; the partial files keep every finished demo and the same command
resumes), and a worker whose parent died stops the same way instead of recording on unseen.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import queue as queue_module
import signal
import sys
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import h5py
import numpy as np

from spread.benchmarks.base import ACTION_DIM
from spread.data.hdf5 import DemoFileError, DemoWriter, demo_file_name, inspect_demo_file, partial_path
from spread.files import RunWriteError, check_folder, make_dir, waiting_lock
from spread.signals import StoppedBySignal, StopRequest

# The expert must solve at least this fraction of attempts, judged after MIN_ATTEMPTS_TO_JUDGE.
MIN_SUCCESS_RATE = 0.5
MIN_ATTEMPTS_TO_JUDGE = 20


class ExpertFailure(RuntimeError):
    """The scripted expert fails too often to record the requested demonstrations."""


class RecordingError(RuntimeError):
    """Recording one task's demos failed in a worker process; names the task and the cause."""


class RecordingRequestError(ValueError, IndexError):
    """A recording that cannot be asked for: an unknown benchmark or task, num_demos < 1, ... (an
    IndexError too, for an unknown task, as ``bench.task`` raises)."""


class RecordingStopped(StoppedBySignal):
    """SIGINT / SIGTERM stopped a recording between demos; the partial file resumes."""


# armed (its handlers installed) by `spread record` and in its worker processes only: a library
# caller such as the trainer keeps its own signal handling
STOP = StopRequest("after the demo being recorded; the partial file keeps every finished one")


def _check_expert_action(action, task_name: str) -> np.ndarray:
    action = np.asarray(action, dtype=np.float32)
    if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
        raise ValueError(
            f"{task_name}: expert returned an invalid action {action!r} (need finite, shape (7,))"
        )
    return action


def run_expert_episode(bench, env, expert, task_index: int, attempt: int, seed: int) -> dict | None:
    """One expert episode from demo init state ``attempt``; the recorded arrays, or None on failure.

    As in evaluation, ``bench.settle_steps`` no-op steps follow the reset (not recorded), and the
    episode is cut at ``bench.max_steps``. Each step records the observation and simulator state
    *before* the action, as LIBERO's files do.
    """
    task = bench.task(task_index)
    rng = np.random.default_rng([seed, task_index, attempt])
    obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"init_state": attempt, "split": "demo"})
    no_op = np.zeros(ACTION_DIM, dtype=np.float32)
    for _ in range(bench.settle_steps):
        obs, *_ = env.step(no_op)
    expert.reset(env, rng)
    frames: dict[str, list] = {key: [] for key, value in obs.items() if isinstance(value, np.ndarray)}
    actions, states = [], []
    for _ in range(bench.max_steps):
        action = _check_expert_action(expert.act(obs, env), task.name)
        for key in frames:
            frames[key].append(np.array(obs[key]))
        states.append(np.asarray(env.get_state(), dtype=np.float64))
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("success", False):
            return {
                "actions": np.stack(actions),
                "states": np.stack(states),
                "obs": {key: np.stack(values) for key, values in frames.items()},
            }
        if terminated or truncated:
            break
    return None


def _discard_stale_partial(partial: Path, version: str) -> None:
    """An unfinished recording made by another benchmark version must not be extended."""
    if not partial.exists():
        return
    try:
        with h5py.File(partial, "r") as handle:
            recorded = str(handle["data"].attrs.get("benchmark_version", ""))
    except (OSError, KeyError):
        return  # unreadable: DemoWriter discards it with its own warning
    if recorded != version:
        warnings.warn(
            f"discarding {partial}: recorded with benchmark version {recorded!r}, now {version!r}",
            stacklevel=3,
        )
        partial.unlink()


def _finished_file_state(bench, task, path: Path, num_demos: int, image_size: int) -> str:
    """'done', 'extend' (valid, too few demos), or 'redo' (unreadable: re-record it)."""
    try:
        info = inspect_demo_file(path)
    except DemoFileError as exc:
        warnings.warn(f"re-recording {exc}", stacklevel=2)  # exc names the file
        return "redo"
    recorded = (
        info.attrs.get("benchmark"),
        info.attrs.get("task_name"),
        info.obs_shapes["agentview_rgb"][:2],
        str(info.attrs.get("benchmark_version", "")),
    )
    wanted = (bench.name, task.name, (image_size, image_size), bench.version)
    if recorded != wanted:
        raise DemoFileError(
            path,
            "data.attrs",
            f"holds (benchmark, task, image size, benchmark version) {recorded}, not {wanted}; "
            "choose another output directory or delete the file",
        )
    return "done" if info.n_demos >= num_demos else "extend"


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file beside a demo file (kept after use: deleting it would let two recorders in)."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def recording_lock(path: Path):
    """Hold ``path``'s lock; when another process holds it, say so once and wait for it."""
    return waiting_lock(lock_path(path), f"waiting for another process to finish recording {path}")


def record_task(
    bench,
    task_index: int,
    out_dir: str | os.PathLike,
    num_demos: int = 50,
    *,
    image_size: int = 128,
    seed: int = 0,
    max_attempts: int | None = None,
    min_success_rate: float = MIN_SUCCESS_RATE,
    on_demo: Callable[[int], None] | None = None,
) -> Path:
    """Record (or finish recording) ``num_demos`` successful expert demos of one task."""
    task = bench.task(task_index)
    path = Path(out_dir) / demo_file_name(task.name)
    # a complete file is used without the lock (which is a file written beside it), so a read-only
    # dataset needs no write access; a recorder checks again under the lock, where another may have
    # finished the file meanwhile
    if _is_complete(bench, task, path, num_demos, image_size):
        if on_demo:
            on_demo(num_demos)
        return path
    with recording_lock(path):
        return _record_task_locked(
            bench, task_index, path, num_demos, image_size, seed, max_attempts, min_success_rate, on_demo
        )


def _is_complete(bench, task, path: Path, num_demos: int, image_size: int) -> bool:
    if not path.exists():
        return False
    with warnings.catch_warnings():  # an unreadable file is warned about once, where it is re-recorded
        warnings.simplefilter("ignore")
        return _finished_file_state(bench, task, path, num_demos, image_size) == "done"


def _record_task_locked(
    bench, task_index, path, num_demos, image_size, seed, max_attempts, min_success_rate, on_demo
) -> Path:
    task = bench.task(task_index)
    if path.exists():
        state = _finished_file_state(bench, task, path, num_demos, image_size)
        if state == "done":
            if on_demo:
                on_demo(num_demos)
            return path
        if state == "extend":
            os.replace(path, partial_path(path))  # reopen it as an unfinished recording
        else:
            path.unlink()
    if not hasattr(bench, "expert"):
        raise ValueError(f"benchmark {bench.name!r} has no scripted expert (bench.expert(k))")
    max_attempts = max_attempts if max_attempts is not None else 4 * num_demos + MIN_ATTEMPTS_TO_JUDGE

    def open_writer(resume: bool) -> DemoWriter:
        return DemoWriter(
            path,
            benchmark=bench.name,
            task_name=task.name,
            language=task.language,
            image_convention=bench.image_convention,
            scripted=True,
            benchmark_version=bench.version,
            env_args={"env_kwargs": {"image_size": image_size}, "task_index": task_index, "seed": seed},
            resume=resume,
        )

    _discard_stale_partial(partial_path(path), bench.version)
    writer = open_writer(resume=True)
    shape = writer.obs_shapes().get("agentview_rgb", (image_size, image_size))[:2]
    if shape != (image_size, image_size):
        warnings.warn(f"discarding {writer.partial}: recorded at image size {shape}", stacklevel=2)
        writer.close()
        writer = open_writer(resume=False)
    with writer:
        done_attempts = [int(a["attempt"]) for a in writer.demo_attrs() if "attempt" in a]
        attempt = max(done_attempts) + 1 if done_attempts else writer.n_demos
        if on_demo and writer.n_demos:
            on_demo(min(writer.n_demos, num_demos))
        env = bench.make_env(task_index, image_size=image_size)
        expert = bench.expert(task_index)
        try:
            while writer.n_demos < num_demos:
                rate = writer.n_demos / attempt if attempt else 1.0
                if attempt >= MIN_ATTEMPTS_TO_JUDGE and rate < min_success_rate:
                    raise ExpertFailure(
                        f"{bench.name} task {task_index} ({task.name}): the scripted expert succeeded in "
                        f"{writer.n_demos} of {attempt} attempts ({rate:.0%} < {min_success_rate:.0%})"
                    )
                if attempt >= max_attempts:
                    raise ExpertFailure(
                        f"{bench.name} task {task_index} ({task.name}): only {writer.n_demos} of {num_demos} "
                        f"demos after {attempt} attempts (max_attempts={max_attempts})"
                    )
                episode = run_expert_episode(bench, env, expert, task_index, attempt, seed)
                if episode is not None:
                    writer.append(episode["actions"], episode["obs"], episode["states"], attempt=attempt)
                    if on_demo:
                        on_demo(1)
                attempt += 1
                if STOP.signum is not None:
                    raise RecordingStopped(
                        f"{task.name}: stopped by {signal.Signals(STOP.signum).name} after {writer.n_demos} "
                        f"of {num_demos} demos, kept in {writer.partial}; the same command resumes",
                        STOP.signum,
                    )
        finally:
            env.close()
        return writer.finalize()


# ------------------------------------------------------------------ many tasks, many processes

_progress_queue = None  # set in each worker process
_parent = None


def _init_worker(progress_queue, parent: int) -> None:
    global _progress_queue, _parent
    _progress_queue, _parent = progress_queue, parent
    # a worker only notes a signal (never stops mid-write): its parent forwards the one it got, and
    # Ctrl-C reaches the whole process group as well
    for signum in StopRequest.SIGNALS:
        signal.signal(signum, _note_stop)
    _stop_when_parent_dies()
    if os.getppid() != parent:  # it died before the line above took effect
        STOP.signum = signal.SIGTERM


def _note_stop(signum, frame) -> None:
    STOP.signum = signum


def _stop_when_parent_dies() -> None:
    """Have the kernel send SIGTERM when the parent dies (Linux's PR_SET_PDEATHSIG; elsewhere a
    worker of a killed parent records its task to the end)."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)


def _record_task_in_worker(bench, task_index: int, out_dir: str, num_demos: int, kwargs: dict) -> str:
    def report(n: int) -> None:
        _progress_queue.put(n)

    try:
        return str(record_task(bench, task_index, out_dir, num_demos, on_demo=report, **kwargs))
    except RecordingStopped as stop:
        if os.getppid() != _parent:  # no one to report to: the pool would wait for work forever
            os._exit(stop.exit_status)
        raise


def record_demos(
    bench,
    out_dir: str | os.PathLike,
    tasks: Sequence[int] | None = None,
    num_demos: int = 50,
    *,
    workers: int = 0,
    image_size: int = 128,
    seed: int = 0,
    max_attempts: int | None = None,
    min_success_rate: float = MIN_SUCCESS_RATE,
    progress: bool = True,
) -> list[Path]:
    """Record demos for ``tasks`` (default: all) into ``out_dir``; return the files in task order.

    ``workers=0`` records in this process; ``workers=N`` uses N spawned processes, one task each at
    a time. Already finished files are validated and skipped, interrupted ones resumed.
    """
    from tqdm.auto import tqdm

    tasks = list(range(bench.n_tasks)) if tasks is None else [int(k) for k in tasks]
    unknown = [k for k in tasks if not 0 <= k < bench.n_tasks]
    if unknown:  # before any work
        raise RecordingRequestError(
            f"{bench.name} has tasks 0..{bench.n_tasks - 1}; asked for {', '.join(map(str, unknown))}"
        )
    if num_demos < 1 or image_size < 8 or workers < 0:
        raise RecordingRequestError(f"need num_demos >= 1, image_size >= 8, workers >= 0; got {num_demos}, "
                                    f"{image_size}, {workers}")  # fmt: skip
    out_dir = Path(out_dir)
    if (out_dir / "meta" / "info.json").is_file():  # a LeRobot dataset: its episodes, converted once
        from spread.data.lerobot import lerobot_demo_files

        return lerobot_demo_files(bench, out_dir, tasks, num_demos, image_size)
    check_folder(out_dir)
    make_dir(out_dir)  # a folder it cannot make (read-only, missing in /proc): RunWriteError, one line
    kwargs = dict(
        image_size=image_size, seed=seed, max_attempts=max_attempts, min_success_rate=min_success_rate
    )
    bar = tqdm(total=len(tasks) * num_demos, desc=f"demos {bench.name}", unit="demo", disable=not progress)
    try:
        if workers == 0:
            return [record_task(bench, k, out_dir, num_demos, on_demo=bar.update, **kwargs) for k in tasks]
        ctx = mp.get_context("spawn")
        progress_queue = ctx.Queue()
        with ProcessPoolExecutor(
            min(workers, len(tasks)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(progress_queue, os.getpid()),
        ) as pool:
            futures = [
                pool.submit(_record_task_in_worker, bench, k, str(out_dir), num_demos, kwargs) for k in tasks
            ]
            forwarded = False
            while not all(f.done() for f in futures):
                if STOP.signum is not None and not forwarded:  # a signal to this process alone
                    forwarded = True
                    for future in futures:
                        future.cancel()  # the tasks not started yet
                    for child in mp.active_children():
                        os.kill(child.pid, signal.SIGTERM)
                try:
                    bar.update(progress_queue.get(timeout=0.2))
                except queue_module.Empty:
                    pass
            while not progress_queue.empty():
                bar.update(progress_queue.get())
            stopped = [f.exception() for f in futures if not f.cancelled()]
            stopped = [e for e in stopped if isinstance(e, RecordingStopped)]
            if stopped:
                raise stopped[0]
            if any(f.cancelled() for f in futures):
                unstarted = [k for k, f in zip(tasks, futures) if f.cancelled()]
                name = signal.Signals(STOP.signum).name
                raise RecordingStopped(f"stopped by {name} before tasks {unstarted} started", STOP.signum)
            paths = []
            for k, future in zip(tasks, futures):
                try:
                    paths.append(Path(future.result()))
                except (ExpertFailure, DemoFileError, RunWriteError):  # already name the task or the file
                    raise
                except Exception as exc:  # a worker's bug, a full disk, a worker killed: one line
                    cause = " ".join(f"{type(exc).__name__}: {exc}".split())
                    raise RecordingError(
                        f"recording {bench.name} task {k} ({bench.task(k).name}) failed: {cause}"
                    ) from exc
            return paths
    finally:
        bar.close()
