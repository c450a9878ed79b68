"""Demonstration files in LIBERO's HDF5 layout: an append-only writer and a validating reader.

Layout (what LIBERO's ``scripts/create_dataset.py`` writes, and robomimic reads)::

    data/                         attrs: env_name, problem_info (JSON), env_args (JSON), num_demos, total,
                                         + ours: benchmark, task_name, language, image_convention, scripted
      demo_0/                     attrs: num_samples, init_state (+ ours: attempt)
        actions   (T, 7) float
        states    (T, S) float64  flat simulator state before each action
        rewards   (T,)   uint8    1 on the last (successful) step, as LIBERO writes them
        dones     (T,)   uint8    1 on the last step
        obs/agentview_rgb (T, H, W, 3) uint8, obs/eye_in_hand_rgb, obs/joint_states (T, Dj), ...

The writer appends one episode at a time to ``<name>.partial`` and only ``finalize()`` renames it to
the final name, so a file under its final name is always complete. ``num_samples`` is the last thing
written for a demo: a demo group without it is an interrupted write and is dropped on resume.
Every array is written with HDF5's fletcher32 checksum (which any HDF5 reader checks), so a flipped
bit fails the read with ``DemoFileError`` instead of loading as a wrong number.

A full disk: HDF5 does not survive a write the disk refuses (the failure surfaces in deallocators,
as tracebacks Python cannot catch, and the process then segfaults or aborts). So before h5py writes
anything the writer allocates the room it may need past the file's end (``posix_fallocate``, a
demo's uncompressed size plus its metadata), and gives back the unused rest after the flush. A disk
without that room is a ``DiskFullError`` raised before h5py wrote a byte: the partial file stays as
it was after its last demo, and the same command resumes from it.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from spread.benchmarks.base import ACTION_DIM, CAMERA_KEYS, OBS_KEYS
from spread.files import DiskFullError, RunWriteError, make_dir, naming_write_errors, write_error

PARTIAL_SUFFIX = ".partial"
IMAGE_CONVENTIONS = ("upright", "flipped")
_DEMO_NAME = re.compile(r"^demo_(\d+)$")
# JSON-encoded attributes (LIBERO / robomimic store these as JSON strings)
_JSON_ATTRS = ("problem_info", "env_args")
# room allocated before h5py writes (DemoWriter._reserve): more than HDF5 can use, measured in
# tests/test_hdf5.py, since a write past it on a full disk is the crash the room is there to prevent
HEADROOM = 32 * 1024  # the file's own metadata: attributes, the group index, a grown B-tree
PER_DATASET = 8 * 1024  # a dataset's object header, chunk index and attributes
PER_CHUNK = 64  # a chunk's index entry, checksum and gzip's worst-case growth
# posix_fallocate's "this file system cannot": then free space is checked instead
_NO_FALLOCATE = frozenset({errno.EINVAL, errno.EOPNOTSUPP, errno.ENOSYS, errno.ENODEV, errno.ESPIPE})


class DemoFileError(ValueError):
    """A demonstration file is missing, unreadable or malformed; names the file and the key."""

    def __init__(self, path: str | os.PathLike, key: str | None, problem: str):
        self.path = Path(path)
        self.key = key
        self.problem = problem
        where = f"{self.path}" + (f" [{key}]" if key else "")
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # picklable, so it crosses process boundaries intact
        return (type(self), (self.path, self.key, self.problem))


def demo_file_name(task_name: str) -> str:
    """The file name LIBERO uses for a task's demonstrations."""
    return f"{task_name}_demo.hdf5"


def partial_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


def is_image_key(key: str) -> bool:
    return key in CAMERA_KEYS or key.endswith("_rgb") or key.endswith("_image")


def _decode(value):
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _demo_names(group: h5py.Group) -> list[str]:
    """Demo group names in numeric order (demo_2 before demo_10), as LIBERO's loaders sort them."""
    names = [name for name in group.keys() if _DEMO_NAME.match(name)]
    return sorted(names, key=lambda name: int(_DEMO_NAME.match(name).group(1)))


# ----------------------------------------------------------------------------------------------- reading


@dataclass
class DemoFileInfo:
    """What the structure of a file says, without reading its arrays."""

    path: Path
    demo_names: list[str]
    lengths: list[int]
    action_dim: int
    obs_shapes: dict[str, tuple[int, ...]]  # per-step shape of each obs key
    language: str
    attrs: dict = field(default_factory=dict)

    @property
    def n_demos(self) -> int:
        return len(self.demo_names)

    @property
    def total(self) -> int:
        return sum(self.lengths)


@dataclass
class TaskDemos:
    """All demonstrations of one task, in memory."""

    path: Path
    language: str
    demo_names: list[str]
    actions: list[np.ndarray]  # each (T_i, 7) float32
    obs: dict[str, list[np.ndarray]]  # key -> one (T_i, ...) array per demo
    states: list[np.ndarray] | None  # each (T_i, S) float64; None when the file has none
    attrs: dict  # the `data` group's attributes; problem_info / env_args parsed from JSON

    @property
    def n_demos(self) -> int:
        return len(self.actions)

    @property
    def lengths(self) -> list[int]:
        return [len(a) for a in self.actions]

    @property
    def image_convention(self) -> str | None:
        return self.attrs.get("image_convention")


def _read_attrs(path: Path, group: h5py.Group) -> dict:
    attrs = {key: _decode(value) for key, value in group.attrs.items()}
    for key in _JSON_ATTRS:
        if isinstance(attrs.get(key), str):
            try:
                attrs[key] = json.loads(attrs[key])
            except json.JSONDecodeError as exc:
                raise DemoFileError(path, f"data.attrs[{key}]", f"not valid JSON ({exc})") from None
    return attrs


def _language(path: Path, attrs: dict) -> str:
    if isinstance(attrs.get("language"), str) and attrs["language"]:
        return attrs["language"]
    info = attrs.get("problem_info")
    if isinstance(info, dict) and isinstance(info.get("language_instruction"), str):
        return info["language_instruction"]
    raise DemoFileError(
        path, "data.attrs[problem_info]", "no language instruction (problem_info.language_instruction)"
    )


def inspect_demo_file(
    path: str | os.PathLike,
    obs_keys: Sequence[str] = OBS_KEYS,
    action_dim: int = ACTION_DIM,
) -> DemoFileInfo:
    """Validate a file's structure (keys, shapes, dtypes) without loading its arrays."""
    path = Path(path)
    if not path.is_file():
        raise DemoFileError(path, None, "file not found")
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise DemoFileError(path, None, f"not a readable HDF5 file (corrupt or truncated?): {exc}") from None
    with handle:
        return _inspect_open(path, handle, obs_keys, action_dim)


def _inspect_open(path: Path, handle: h5py.File, obs_keys, action_dim) -> DemoFileInfo:
    if "data" not in handle or not isinstance(handle["data"], h5py.Group):
        raise DemoFileError(path, "data", "no 'data' group: not a LIBERO/robomimic demonstration file")
    data = handle["data"]
    attrs = _read_attrs(path, data)
    language = _language(path, attrs)
    convention = attrs.get("image_convention")
    if convention is not None and convention not in IMAGE_CONVENTIONS:
        raise DemoFileError(
            path, "data.attrs[image_convention]", f"{convention!r} is not one of {IMAGE_CONVENTIONS}"
        )
    names = _demo_names(data)
    if not names:
        raise DemoFileError(path, "data", "contains no demo_<i> groups")
    lengths: list[int] = []
    obs_shapes: dict[str, tuple[int, ...]] = {}
    for name in names:
        demo = data[name]
        key = f"data/{name}/actions"
        if "actions" not in demo:
            raise DemoFileError(path, key, "missing")
        actions = demo["actions"]
        if actions.ndim != 2 or actions.shape[1] != action_dim:
            raise DemoFileError(path, key, f"shape {actions.shape}, expected (T, {action_dim})")
        length = actions.shape[0]
        if length == 0:
            raise DemoFileError(path, key, "empty episode (0 steps)")
        if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != length:
            raise DemoFileError(
                path, f"data/{name}.attrs[num_samples]", f"{int(demo.attrs['num_samples'])} != {length} steps"
            )
        for extra in ("states", "rewards", "dones"):
            if extra in demo and demo[extra].shape[0] != length:
                raise DemoFileError(
                    path, f"data/{name}/{extra}", f"{demo[extra].shape[0]} steps, actions have {length}"
                )
        if obs_keys and "obs" not in demo:
            raise DemoFileError(path, f"data/{name}/obs", "missing")
        for obs_key in obs_keys:
            key = f"data/{name}/obs/{obs_key}"
            if obs_key not in demo["obs"]:
                raise DemoFileError(path, key, "missing")
            dataset = demo["obs"][obs_key]
            if dataset.shape[0] != length:
                raise DemoFileError(path, key, f"{dataset.shape[0]} steps, actions have {length}")
            step_shape = tuple(dataset.shape[1:])
            if is_image_key(obs_key):
                if dataset.dtype != np.uint8 or len(step_shape) != 3 or step_shape[2] != 3:
                    raise DemoFileError(
                        path, key, f"image must be uint8 (T, H, W, 3); got {dataset.dtype} {dataset.shape}"
                    )
            elif len(step_shape) != 1 or not np.issubdtype(dataset.dtype, np.number):
                raise DemoFileError(path, key, f"want numeric (T, D); got {dataset.dtype} {dataset.shape}")
            if obs_shapes.setdefault(obs_key, step_shape) != step_shape:
                raise DemoFileError(
                    path, key, f"per-step shape {step_shape} differs from earlier {obs_shapes[obs_key]}"
                )
        lengths.append(length)
    return DemoFileInfo(path, names, lengths, action_dim, obs_shapes, language, attrs)


def read_task_demos(
    path: str | os.PathLike,
    obs_keys: Sequence[str] = OBS_KEYS,
    action_dim: int = ACTION_DIM,
    load_states: bool = True,
) -> TaskDemos:
    """Load and validate all demos of one task file (ours or an official LIBERO file).

    Raises ``DemoFileError`` naming the file and the offending key for a missing/corrupt file, a
    missing group or dataset, inconsistent lengths, a wrong action dimension, non-uint8 images or
    non-finite actions / low-dimensional observations.
    """
    path = Path(path)
    info = inspect_demo_file(path, obs_keys, action_dim)
    actions: list[np.ndarray] = []
    obs: dict[str, list[np.ndarray]] = {key: [] for key in obs_keys}
    states: list[np.ndarray] | None = [] if load_states else None
    with h5py.File(path, "r") as handle:
        data = handle["data"]
        for name in info.demo_names:
            demo = data[name]
            key = f"data/{name}/actions"
            try:
                act = np.asarray(demo["actions"][()], dtype=np.float32)
                _check_finite(path, key, act)
                actions.append(act)
                for obs_key in obs_keys:
                    key = f"data/{name}/obs/{obs_key}"
                    array = demo["obs"][obs_key][()]
                    if not is_image_key(obs_key):
                        array = np.asarray(array, dtype=np.float32)
                        _check_finite(path, key, array)
                    obs[obs_key].append(array)
                if states is not None:
                    key = f"data/{name}/states"
                    if "states" not in demo:
                        states = None  # official files always have them; tolerate files without
                    else:
                        states.append(np.asarray(demo["states"][()], dtype=np.float64))
            except OSError as exc:  # a truncated or bit-flipped file opens but fails when the data is read
                again = (
                    "; delete it and the same command records it again" if info.attrs.get("scripted") else ""
                )
                problem = f"unreadable (truncated or corrupt file?): {exc}{again}"
                raise DemoFileError(path, key, problem) from None
    return TaskDemos(path, info.language, info.demo_names, actions, obs, states, info.attrs)


def _check_finite(path: Path, key: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        raise DemoFileError(path, key, "contains NaN or infinite values")


# ----------------------------------------------------------------------------------------------- writing


def demo_bytes(actions: np.ndarray, arrays: Mapping[str, np.ndarray]) -> int:
    """At most the bytes one demo adds to a file: its arrays uncompressed, and their metadata."""
    raw = actions.nbytes + sum(value.nbytes for value in arrays.values())
    raw += arrays["states"][0].nbytes if "states" in arrays else 0  # init_state, an attribute
    chunks = sum(math.ceil(len(value) / 16) for value in arrays.values() if value.ndim == 4)
    return raw + raw // 100 + PER_CHUNK * chunks + PER_DATASET * (len(arrays) + 2) + HEADROOM


def _kept(n_demos: int, n_bytes: int | None = None) -> str:
    """What a full disk left of a partial demo file, for DiskFullError's line."""
    need = f" (the next write needs up to {n_bytes / 1e6:.1f} MB)" if n_bytes else ""
    if not n_demos:
        return f"no demo had been recorded in it yet; the same command records it once there is room{need}"
    return (
        f"its {n_demos} finished demo(s) are kept in it, and the same command resumes after them once "
        f"there is room{need}"
    )


class DemoWriter:
    """Append successful episodes to ``<path>.partial``; ``finalize()`` publishes ``<path>``.

    ``resume=True`` continues an existing partial file: complete demos are kept, an interrupted
    last demo (no ``num_samples``) is dropped, and a partial that cannot be opened is discarded
    with a warning. Use as a context manager: leaving the block by an exception keeps the partial
    (for a later resume) without finalizing it.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        benchmark: str,
        task_name: str,
        language: str,
        image_convention: str = "upright",
        scripted: bool = True,
        benchmark_version: str = "",
        env_name: str | None = None,
        env_args: Mapping | None = None,
        problem_info: Mapping | None = None,
        resume: bool = False,
        compression: str | None = "gzip",
    ):
        if image_convention not in IMAGE_CONVENTIONS:
            raise ValueError(f"image_convention must be one of {IMAGE_CONVENTIONS}; got {image_convention!r}")
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.compression = compression
        self._identity = (benchmark, task_name)
        make_dir(self.path.parent)
        self._file = self._open(resume)
        data = self._file.require_group("data")
        info = {"problem_name": task_name, "domain_name": benchmark, "language_instruction": language}
        info.update(problem_info or {})
        args = {"type": "spread", "env_name": env_name or benchmark, "env_kwargs": {}}
        args.update(env_args or {})
        data.attrs["env_name"] = env_name or benchmark
        data.attrs["problem_info"] = json.dumps(info)
        data.attrs["env_args"] = json.dumps(args)
        data.attrs["benchmark"] = benchmark
        data.attrs["task_name"] = task_name
        data.attrs["language"] = language
        data.attrs["image_convention"] = image_convention
        data.attrs["scripted"] = bool(scripted)
        data.attrs["benchmark_version"] = str(benchmark_version)
        self._data = data
        self._flush()

    def _open(self, resume: bool) -> h5py.File:
        if resume and self.partial.exists():
            try:
                handle = h5py.File(self.partial, "a")
                if "data" in handle and isinstance(handle["data"], h5py.Group):
                    complete = [n for n in handle["data"] if "num_samples" in handle["data"][n].attrs]
                else:
                    complete = []
                try:  # before the first change: the file is as its last demo left it
                    self._reserve(handle, HEADROOM, len(complete))
                except RunWriteError:
                    handle.close()
                    raise
                data = handle.require_group("data")
                stored = (_decode(data.attrs.get("benchmark")), _decode(data.attrs.get("task_name")))
                if data.attrs.keys() and stored != self._identity:
                    handle.close()
                    raise ValueError(f"it holds demos of {stored}, not {self._identity}")
                for name in list(data.keys()):
                    if not _DEMO_NAME.match(name) or "num_samples" not in data[name].attrs:
                        del data[name]  # an episode whose write was interrupted
                self._renumber(data)
                return handle
            except RunWriteError:
                raise  # a disk without room (or over a size limit): its demos are kept for when it has
            except (OSError, KeyError, TypeError, ValueError) as exc:
                warnings.warn(f"discarding unreadable partial demo file {self.partial}: {exc}", stacklevel=3)
        if self.partial.exists():
            self.partial.unlink()
        with naming_write_errors(self.partial, _kept(0)):  # HDF5 fails cleanly here, before any file state
            handle = h5py.File(self.partial, "w")
        try:
            self._reserve(handle, HEADROOM, 0)
        except RunWriteError:
            handle.close()
            self.partial.unlink()  # empty: not worth the space it holds
            raise
        return handle

    def _reserve(self, handle: h5py.File, n_bytes: int, n_demos: int) -> None:
        """Allocate ``n_bytes`` on disk past the end of ``handle``'s file before h5py writes them
        (see the module's docstring); a disk without them is a DiskFullError naming the file."""
        fid = handle.id
        end = fid.get_filesize()  # HDF5's end of file: the on-disk size may be larger, never smaller
        try:
            fd = fid.get_vfd_handle()
        except Exception:  # noqa: BLE001 - a driver without a descriptor: check the free space
            fd = None
        try:
            if not isinstance(fd, int) or not hasattr(os, "posix_fallocate"):
                raise OSError(errno.EOPNOTSUPP, "no fallocate")
            os.posix_fallocate(fd, end, n_bytes)
            return
        except OSError as exc:
            if isinstance(fd, int):
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, end)  # what a failed allocation took, back
            if exc.errno is not None and exc.errno not in _NO_FALLOCATE:
                raise write_error(self.partial, exc.errno, _kept(n_demos, n_bytes)) from None
        stat = os.statvfs(self.partial.parent)
        if stat.f_bavail * stat.f_frsize < n_bytes:
            raise DiskFullError(self.partial, errno.ENOSPC, _kept(n_demos, n_bytes))

    def _flush(self) -> None:
        """Flush, then give back the room ``_reserve`` allocated that HDF5 did not use."""
        self._file.flush()
        with contextlib.suppress(Exception):  # only space is at stake; the file is whole without it
            fid = self._file.id
            os.ftruncate(fid.get_vfd_handle(), fid.get_filesize())

    @staticmethod
    def _renumber(data: h5py.Group) -> None:
        # keep demo_0..demo_{n-1} contiguous so appended demos never collide with kept ones
        for index, name in enumerate(_demo_names(data)):
            if name != f"demo_{index}":
                data.move(name, f"demo_{index}")

    @property
    def n_demos(self) -> int:
        return len(_demo_names(self._data))

    def demo_attrs(self) -> list[dict]:
        """Attributes of the demos written so far (e.g. ``attempt`` for resuming a recording)."""
        return [{k: _decode(v) for k, v in self._data[n].attrs.items()} for n in _demo_names(self._data)]

    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step observation shapes of the first demo written so far ({} when there is none)."""
        names = _demo_names(self._data)
        if not names:
            return {}
        obs = self._data[names[0]]["obs"]
        return {key: tuple(obs[key].shape[1:]) for key in obs}

    def append(
        self,
        actions: np.ndarray,
        obs: Mapping[str, np.ndarray],
        states: np.ndarray | None = None,
        rewards: np.ndarray | None = None,
        dones: np.ndarray | None = None,
        **demo_attrs,
    ) -> int:
        """Write one complete episode; returns its demo index."""
        if self._file is None:
            raise RuntimeError(f"{self.partial}: writer already finalized or closed")
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or len(actions) == 0:
            raise ValueError(f"actions must be (T>0, {ACTION_DIM}); got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions contain NaN or infinite values")
        length = len(actions)
        arrays = {f"obs/{key}": np.asarray(value) for key, value in obs.items()}
        if states is not None:
            arrays["states"] = np.asarray(states, dtype=np.float64)
        done_flags = np.zeros(length, dtype=np.uint8)
        done_flags[-1] = 1  # LIBERO marks only the final (successful) step
        arrays["rewards"] = done_flags if rewards is None else np.asarray(rewards)
        arrays["dones"] = done_flags if dones is None else np.asarray(dones)
        for key, value in arrays.items():
            if value.shape[:1] != (length,):
                raise ValueError(f"{key} has {value.shape[:1]} steps; actions have {length}")
            if key.startswith("obs/") and is_image_key(key[4:]):
                if value.dtype != np.uint8 or value.ndim != 4 or value.shape[-1] != 3:
                    raise ValueError(f"{key} must be uint8 (T, H, W, 3); got {value.dtype} {value.shape}")
        index = self.n_demos
        self._reserve(self._file, demo_bytes(actions, arrays), index)
        group = self._data.create_group(f"demo_{index}")
        # fletcher32: a flipped bit fails the read (DemoFileError) instead of training on a wrong number
        group.create_dataset("actions", data=actions, fletcher32=True)
        for key, value in arrays.items():
            image = value.ndim == 4
            group.create_dataset(
                key,
                data=value,
                compression=self.compression if image else None,
                compression_opts=1 if image and self.compression == "gzip" else None,
                chunks=(min(length, 16), *value.shape[1:]) if image else None,
                fletcher32=True,
            )
        if states is not None:
            group.attrs["init_state"] = arrays["states"][0]
        for key, value in demo_attrs.items():
            group.attrs[key] = value
        group.attrs["num_samples"] = length  # last: marks the demo complete
        self._flush()
        return index

    def finalize(self) -> Path:
        """Write the totals and atomically publish the file under its final name."""
        if self._file is None:
            raise RuntimeError(f"{self.partial}: writer already finalized or closed")
        names = _demo_names(self._data)
        if not names:
            raise ValueError(f"{self.partial}: refusing to finalize a file with no demos")
        self._reserve(self._file, HEADROOM, len(names))
        self._data.attrs["num_demos"] = len(names)
        self._data.attrs["total"] = int(sum(int(self._data[n].attrs["num_samples"]) for n in names))
        self._flush()  # before closing: a closed file can no longer say where it ends
        self._file.close()
        self._file = None
        os.replace(self.partial, self.path)
        return self.path

    def close(self) -> None:
        """Close without publishing (the partial file stays for a later resume)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
