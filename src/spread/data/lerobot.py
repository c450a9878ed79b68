"""LeRobotDataset folders <-> our LIBERO-layout HDF5 demonstrations (`spread convert`).

The LeRobot side is the on-disk format ``v3.0`` that lerobot 0.4 to 0.6 read with
``LeRobotDataset(repo_id, root=DIR)``::

    meta/info.json                      codebase_version, fps, features, totals, path templates
    meta/tasks.parquet                  one row per instruction: task_index, indexed by the task string
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, where its rows and
                                        video frames are, and per-episode stats/<feature>/<stat>
    meta/stats.json                     the stats over all episodes
    data/chunk-000/file-000.parquet     one row per frame, one row group per episode
    videos/<camera>/chunk-000/file-000.mp4     the episodes of a data file one after another
    meta/spread.json                    ours (lerobot ignores it): what a faithful way back needs

Key names are those of LeRobot's LIBERO port (lerobot/libero, HuggingFaceVLA/libero):
``observation.images.image`` (agentview_rgb), ``observation.images.wrist_image`` (eye_in_hand_rgb),
``observation.state``, ``action``. ``observation.state`` is the port's 8-d [ee_pos, ee_ori (axis-angle),
gripper_states] where a file has those, else [joint_states, gripper_states] (what spread's policy
reads). Every low-dimensional observation also goes as ``spread.obs.<key>`` and the simulator state as
``spread.sim_state``: names without the ``observation.`` prefix, which LeRobot's policies do not take
as inputs. Rewards and dones are ``next.reward`` / ``next.done``.

Images: AV1 mp4 (libsvtav1, yuv420p, g=2, crf=30: lerobot's defaults) through the ffmpeg that
imageio-ffmpeg ships, or PNG in the parquet files (``video=False``, lossless; dtype ``image``).
LIBERO's raw renders (``image_convention`` "flipped") are rotated 180 degrees on the way out, as
LeRobot's LIBERO port stores them, and back on the way in.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from spread.benchmarks.base import ACTION_DIM, OBS_KEYS
from spread.data.hdf5 import DemoFileError, DemoWriter, demo_file_name, inspect_demo_file, is_image_key

CODEBASE_VERSION = "v3.0"
DEFAULT_FPS = 20  # the control rate of LIBERO (robosuite control_freq) and of the tabletop benchmarks
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
INFO_PATH, TASKS_PATH, STATS_PATH, SPREAD_PATH = (
    "meta/info.json",
    "meta/tasks.parquet",
    "meta/stats.json",
    "meta/spread.json",
)

CAMERA_FEATURES = {
    "agentview_rgb": "observation.images.image",
    "eye_in_hand_rgb": "observation.images.wrist_image",
}
STATE, ACTION, REWARD, DONE = "observation.state", "action", "next.reward", "next.done"
OBS_PREFIX, SIM_STATE = "spread.obs.", "spread.sim_state"
LIBERO_PORT_STATE = ("ee_pos", "ee_ori", "gripper_states")  # 3 + 3 + 2: lerobot/libero's observation.state
ACTION_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
IMAGE_NAMES = ["height", "width", "channel"]
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STATS_FRAMES = 32  # image stats from this many frames of an episode, as lerobot samples them
CODECS = {"av1": "libsvtav1", "h264": "libx264"}  # info.json's video.codec -> ffmpeg encoder
# other datasets' names for the cameras and low-dimensional observations
FOREIGN_CAMERAS = {"observation.images.image2": "eye_in_hand_rgb"}  # lerobot's LIBERO env
FOREIGN_LOWDIM = {"joint_state": "joint_states", "gripper_state": "gripper_states", "ee_state": "ee_states"}


class LeRobotDatasetError(DemoFileError):
    """A LeRobot dataset folder that cannot be read or written; names the file and the problem."""


class LeRobotDependencyError(RuntimeError):
    """pyarrow, which parquet files need, is not installed."""


def _arrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise LeRobotDependencyError(
            "LeRobot datasets need pyarrow (parquet files): pip install 'spread-lil[lerobot]'"
        ) from None
    return pa, pq


def is_lerobot_dataset(path: str | os.PathLike) -> bool:
    """True for a folder with meta/info.json: what ``data.demo_dir`` treats as a LeRobot dataset."""
    return (Path(path) / INFO_PATH).is_file()


def _plain(value):
    """A JSON-able copy of an HDF5 attribute value."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _normalize(text: str) -> str:
    return " ".join(str(text).lower().replace(".", " ").split())


def task_name_from_language(language: str) -> str:
    """LIBERO's file naming: the instruction's words joined by underscores."""
    return re.sub(r"[^a-z0-9]+", "_", language.lower()).strip("_") or "task"


# ------------------------------------------------------------------------------------ HDF5 -> LeRobot


@dataclass
class _Source:
    path: Path
    names: list[str]  # demo groups
    attrs: dict
    language: str


def _source_files(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    if src.is_dir():
        files = sorted(p for p in src.glob("*.hdf5") if p.is_file())
        if files:
            return files
        raise DemoFileError(src, None, "holds no .hdf5 demonstration files")
    raise DemoFileError(src, None, "not found")


def _obs_layout(path: Path, names: list[str]) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    with h5py.File(path, "r") as handle:
        obs = handle["data"][names[0]].get("obs")
        if obs is None:
            raise DemoFileError(path, f"data/{names[0]}/obs", "missing")
        return {key: (tuple(obs[key].shape[1:]), obs[key].dtype) for key in sorted(obs.keys())}


def _state_parts(lowdim: Sequence[str]) -> list[str]:
    if all(key in lowdim for key in LIBERO_PORT_STATE):
        return list(LIBERO_PORT_STATE)
    if "joint_states" in lowdim and "gripper_states" in lowdim:
        return ["joint_states", "gripper_states"]
    return list(lowdim)


def _camera_feature(key: str) -> str:
    return CAMERA_FEATURES.get(key, f"observation.images.{key}")


def _features(layout, state_dim: int | None, video: bool, fps: int, codec: str) -> tuple[dict, dict]:
    """The info.json features and the obs key -> feature name map."""
    features: dict[str, dict] = {}
    names: dict[str, str] = {}
    for key, (shape, _dtype) in layout.items():
        if is_image_key(key):
            ft = {"dtype": "video" if video else "image", "shape": list(shape), "names": IMAGE_NAMES}
            if video:
                ft["info"] = {
                    "video.height": shape[0],
                    "video.width": shape[1],
                    "video.codec": codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": False,
                }
            features[_camera_feature(key)] = ft
            names[key] = _camera_feature(key)
    lowdim = [key for key in layout if not is_image_key(key)]
    if lowdim:
        parts = _state_parts(lowdim)
        components = [f"{key}_{i}" for key in parts for i in range(layout[key][0][0])]
        features[STATE] = {"dtype": "float32", "shape": [len(components)], "names": components}
    for key in lowdim:
        shape, dtype = layout[key]
        features[OBS_PREFIX + key] = {"dtype": np.dtype(dtype).name, "shape": list(shape), "names": None}
        names[key] = OBS_PREFIX + key
    features[ACTION] = {"dtype": "float32", "shape": [ACTION_DIM], "names": ACTION_NAMES}
    features[REWARD] = {"dtype": "float32", "shape": [1], "names": None}
    features[DONE] = {"dtype": "bool", "shape": [1], "names": None}
    if state_dim:
        features[SIM_STATE] = {"dtype": "float64", "shape": [state_dim], "names": None}
    features.update(json.loads(json.dumps(DEFAULT_FEATURES)))
    return features, names


def _check_same_layout(path: Path, layout: dict, first: Path, first_layout: dict) -> None:
    if set(layout) != set(first_layout):
        raise DemoFileError(
            path, "obs", f"observations {sorted(layout)} differ from {first.name}'s {sorted(first_layout)}"
        )
    for key, (shape, dtype) in layout.items():
        first_shape, first_dtype = first_layout[key]
        if (shape, np.dtype(dtype)) != (first_shape, np.dtype(first_dtype)):
            raise DemoFileError(
                path, f"obs/{key}", f"{dtype} {shape} per step; {first.name} has {first_dtype} {first_shape}"
            )


def _state_dims(path: Path, names: list[str]) -> set[int | None]:
    with h5py.File(path, "r") as handle:
        data = handle["data"]
        return {data[n]["states"].shape[1] if "states" in data[n] else None for n in names}


def hdf5_to_lerobot(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    video: bool = True,
    fps: int = DEFAULT_FPS,
    codec: str = "av1",
    crf: int = 30,
    robot_type: str | None = None,
    force: bool = False,
    progress: bool = False,
) -> Path:
    """Write the demos of ``src`` (one HDF5 file, or a folder of them: one task each) as a LeRobot
    dataset folder ``dst``. Each file's instruction is a task; episodes go file by file, demo by demo.
    Returns ``dst``. The folder appears complete or not at all (written beside it, then renamed)."""
    _arrow()  # before any work: a missing pyarrow is one line
    src, dst = Path(src), Path(dst)
    if codec not in CODECS:
        raise ValueError(f"codec must be one of {sorted(CODECS)}; got {codec!r}")
    if fps < 1:
        raise ValueError(f"fps must be >= 1; got {fps}")
    sources: list[_Source] = []
    layout = None
    state_dims: set[int | None] = set()
    for path in _source_files(src):
        names = inspect_demo_file(path, obs_keys=()).demo_names
        file_layout = _obs_layout(path, names)
        info = inspect_demo_file(path, obs_keys=tuple(file_layout))  # validates every demo's obs
        if layout is None:
            layout, first = file_layout, path
        else:
            _check_same_layout(path, file_layout, first, layout)
        state_dims |= _state_dims(path, names)
        sources.append(_Source(path, info.demo_names, info.attrs, info.language))
    for key, (shape, _dtype) in layout.items():
        if is_image_key(key) and video and (shape[0] % 2 or shape[1] % 2):
            raise DemoFileError(
                first,
                f"obs/{key}",
                f"{shape[:2]} images: yuv420p video needs even sizes; "
                "use images in the parquet files (--images)",
            )
    state_dim = state_dims.pop() if len(state_dims) == 1 else None  # one simulator, or none
    features, names = _features(layout, state_dim, video, fps, codec)
    languages = list(dict.fromkeys(s.language for s in sources))
    _check_dst(dst, force)
    dst.parent.mkdir(parents=True, exist_ok=True)
    stage = dst.parent / f".{dst.name}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    writer = None
    try:
        writer = _LeRobotWriter(stage, features, fps, codec, crf)
        spread_files = []
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(s.names) for s in sources), desc="episodes", disable=not progress)
        for source in sources:
            flipped = source.attrs.get("image_convention") == "flipped"
            first_episode = writer.n_episodes
            demo_attrs = []
            with h5py.File(source.path, "r") as handle:
                for name in source.names:
                    demo = handle["data"][name]
                    try:
                        episode = _read_demo(demo, layout, state_dim)
                    except OSError as exc:
                        raise DemoFileError(source.path, f"data/{name}", f"unreadable: {exc}") from None
                    frames = {}
                    for key in layout:
                        if is_image_key(key):
                            images = episode["obs"][key]
                            frames[names[key]] = images[:, ::-1, ::-1] if flipped else images
                    writer.add_episode(
                        languages.index(source.language), _columns(episode, names, layout), frames
                    )
                    demo_attrs.append(
                        {
                            k: _plain(v)
                            for k, v in demo.attrs.items()
                            if k not in ("num_samples", "init_state")
                        }
                    )
                    bar.update(1)
            spread_files.append(
                {
                    "file": source.path.name,
                    "task_index": languages.index(source.language),
                    "episodes": [first_episode, writer.n_episodes],
                    "attrs": _plain(source.attrs),
                    "demo_attrs": demo_attrs,
                    "rotated_180": flipped,
                }
            )
        bar.close()
        writer.finish(languages, robot_type)
        spread_meta = {"format": 1, "obs": names, "files": spread_files}
        (stage / SPREAD_PATH).write_text(json.dumps(spread_meta, indent=2) + "\n")
        if dst.exists():  # an old dataset (--force) or an empty folder: gone only now, the new one is whole
            shutil.rmtree(dst)
        os.replace(stage, dst)
    except BaseException:
        if writer is not None and not writer.finished:
            writer.abort()
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return dst


def _check_dst(dst: Path, force: bool) -> None:
    """The new folder may take ``dst``: free, an empty folder, or (``force``) an old LeRobot dataset."""
    if dst.exists():
        empty = dst.is_dir() and not any(dst.iterdir())
        if not empty and not (force and is_lerobot_dataset(dst)):
            why = "pass --force to replace it" if is_lerobot_dataset(dst) else "not an empty folder"
            raise LeRobotDatasetError(dst, None, f"already exists ({why})")


def _read_demo(demo: h5py.Group, layout: dict, state_dim: int | None) -> dict:
    actions = np.asarray(demo["actions"][()], dtype=np.float32)
    length = len(actions)
    last = np.zeros(length, dtype=np.uint8)
    last[-1] = 1
    return {
        "actions": actions,
        "obs": {key: demo["obs"][key][()] for key in layout},
        "states": np.asarray(demo["states"][()], dtype=np.float64) if state_dim else None,
        "rewards": demo["rewards"][()] if "rewards" in demo else last,
        "dones": demo["dones"][()] if "dones" in demo else last,
    }


def _columns(episode: dict, names: dict, layout: dict) -> dict[str, np.ndarray]:
    obs = episode["obs"]
    lowdim = [key for key in layout if not is_image_key(key)]
    columns = {}
    if lowdim:
        parts = _state_parts(lowdim)
        columns[STATE] = np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in parts], axis=1)
    for key in lowdim:
        columns[names[key]] = np.asarray(obs[key])
    columns[ACTION] = episode["actions"]
    columns[REWARD] = np.asarray(episode["rewards"], dtype=np.float32).reshape(-1)
    columns[DONE] = np.asarray(episode["dones"]).reshape(-1).astype(bool)
    if episode["states"] is not None:
        columns[SIM_STATE] = episode["states"]
    return columns


# -------------------------------------------------------------------------------- the writer


def _feature_stats(values: np.ndarray, image: bool) -> dict[str, np.ndarray]:
    """lerobot's per-feature stats: min, max, mean, std, count and quantiles (images: per channel
    in [0, 1], shaped (3, 1, 1))."""
    if image:
        pick = np.linspace(0, len(values) - 1, min(len(values), STATS_FRAMES)).round().astype(int)
        sample = values[pick].reshape(-1, 3).astype(np.float64) / 255.0
        stats = _basic_stats(sample)
        stats = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
        stats["count"] = np.array([len(pick)])
        return stats
    values = values.reshape(len(values), -1)
    stats = _basic_stats(values)
    if values.dtype == bool or np.issubdtype(values.dtype, np.integer):
        stats["min"], stats["max"] = values.min(axis=0), values.max(axis=0)
    stats["count"] = np.array([len(values)])
    return stats


def _basic_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    as_float = values.astype(np.float64)
    stats = {
        "min": as_float.min(axis=0),
        "max": as_float.max(axis=0),
        "mean": as_float.mean(axis=0),
        "std": as_float.std(axis=0),
    }
    for name, q in QUANTILES.items():
        stats[name] = np.quantile(as_float, q, axis=0)
    return stats


def _aggregate_stats(episodes: list[dict[str, dict[str, np.ndarray]]]) -> dict:
    """Pooled over episodes, weighted by count, as lerobot's aggregate_stats."""
    out = {}
    for key in episodes[0]:
        parts = [ep[key] for ep in episodes]
        counts = np.array([float(p["count"][0]) for p in parts])
        weights = counts / counts.sum()

        def weighted(stat, parts=parts, weights=weights):
            return sum(w * np.asarray(p[stat], dtype=np.float64) for w, p in zip(weights, parts))

        mean = weighted("mean")
        variance = sum(
            w * (np.asarray(p["std"], dtype=np.float64) ** 2 + (np.asarray(p["mean"]) - mean) ** 2)
            for w, p in zip(weights, parts)
        )
        stats = {
            "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
            "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": np.array([int(counts.sum())]),
        }
        for name in QUANTILES:
            stats[name] = weighted(name)
        out[key] = stats
    return out


def _arrow_type(pa, ft: dict):
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    if list(ft["shape"]) == [1]:
        return scalar
    if len(ft["shape"]) != 1:
        raise ValueError(f"feature shape {ft['shape']} is not supported")
    return pa.list_(scalar, ft["shape"][0])


def _hf_feature(ft: dict) -> dict:
    """The `datasets` feature (stored in each parquet file's metadata) lerobot derives from ``ft``."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if list(ft["shape"]) == [1]:
        return value
    return {"feature": value, "length": ft["shape"][0], "_type": "List"}


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="png")
    return buffer.getvalue()


class _VideoEncoder:
    """One mp4 fed frame by frame to the ffmpeg that imageio-ffmpeg ships."""

    def __init__(self, path: Path, height: int, width: int, fps: int, codec: str, crf: int):
        import imageio_ffmpeg

        self.path, self.frames = path, 0
        path.parent.mkdir(parents=True, exist_ok=True)
        encoder = CODECS[codec]
        options = ["-g", "2", "-crf", str(crf)] + (["-preset", "12"] if encoder == "libsvtav1" else [])
        cmd = [
            imageio_ffmpeg.get_ffmpeg_exe(),
            "-y",
            "-loglevel",
            "error",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            f"{width}x{height}",
            "-r",
            str(fps),
            "-i",
            "-",
            "-c:v",
            encoder,
            "-pix_fmt",
            "yuv420p",
            *options,
            str(path),
        ]
        self.log = tempfile.TemporaryFile()  # the encoder's chatter (SVT-AV1 prints a banner)
        self.process = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self.log
        )

    def write(self, frames: np.ndarray) -> None:
        try:
            self.process.stdin.write(np.ascontiguousarray(frames, dtype=np.uint8).tobytes())
        except BrokenPipeError:
            self.close()  # raises with ffmpeg's own words
        self.frames += len(frames)

    def close(self) -> None:
        if self.process.stdin and not self.process.stdin.closed:
            try:
                self.process.stdin.close()
            except BrokenPipeError:
                pass
        code = self.process.wait()
        self.log.seek(0)
        text = self.log.read().decode("utf-8", "replace")
        self.log.close()
        if code != 0:
            last = " ".join(text.strip().splitlines()[-2:])
            raise LeRobotDatasetError(self.path, None, f"ffmpeg failed (exit {code}): {last}")

    def size_mb(self) -> float:
        return self.path.stat().st_size / 2**20 if self.path.exists() else 0.0


class _LeRobotWriter:
    """Appends episodes to data/ and videos/ files (a new file past lerobot's size limits) and
    writes meta/ at the end."""

    def __init__(self, root: Path, features: dict, fps: int, codec: str, crf: int):
        self.pa, self.pq = _arrow()
        self.root, self.features, self.fps, self.codec, self.crf = root, features, fps, codec, crf
        self.video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
        self.data_keys = [k for k, ft in features.items() if ft["dtype"] != "video"]
        pa = self.pa
        metadata = {
            "huggingface": json.dumps(
                {"info": {"features": {k: _hf_feature(features[k]) for k in self.data_keys}}}
            )
        }
        self.schema = pa.schema(
            [(k, _arrow_type(pa, features[k])) for k in self.data_keys], metadata=metadata
        )
        self.n_episodes = self.n_frames = 0
        self.finished = False
        self.file_index = -1
        self.episodes: list[dict] = []
        self.stats: list[dict] = []
        self._open_file()

    def _location(self) -> tuple[int, int]:
        return divmod(self.file_index, CHUNKS_SIZE)

    def _open_file(self) -> None:
        self.file_index += 1
        chunk, index = self._location()
        path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.data = self.pq.ParquetWriter(path, self.schema, compression="snappy", use_dictionary=True)
        self.data_mb = 0.0
        self.videos: dict[str, _VideoEncoder] = {}

    def _close_file(self) -> None:
        self.data.close()
        for encoder in self.videos.values():
            encoder.close()

    def abort(self) -> None:
        """Stop the encoders of a conversion that failed (its folder is deleted next)."""
        for encoder in self.videos.values():
            encoder.process.kill()
            encoder.process.wait()
            encoder.log.close()
        self.data.close()

    def add_episode(
        self, task_index: int, columns: dict[str, np.ndarray], frames: dict[str, np.ndarray]
    ) -> None:
        length = len(columns[ACTION])
        full = self.data_mb > DATA_FILES_SIZE_IN_MB or any(
            v.size_mb() > VIDEO_FILES_SIZE_IN_MB for v in self.videos.values()
        )
        if full:
            self._close_file()
            self._open_file()
        frame_index = np.arange(length)
        columns = dict(columns)
        columns["timestamp"] = (frame_index / self.fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(length, self.n_episodes)
        columns["index"] = self.n_frames + frame_index
        columns["task_index"] = np.full(length, task_index)
        for key in self.data_keys:
            if self.features[key]["dtype"] == "image":
                columns[key] = [
                    {"bytes": _png(image), "path": f"frame-{i:06d}.png"}
                    for i, image in enumerate(frames[key])
                ]
        table = self._table(columns)
        self.data.write_table(table)  # one row group per episode, as lerobot writes them
        self.data_mb += table.nbytes / 2**20
        chunk, index = self._location()
        row = {
            "episode_index": self.n_episodes,
            "tasks": [None],  # filled in finish()
            "length": length,
            "data/chunk_index": chunk,
            "data/file_index": index,
            "dataset_from_index": self.n_frames,
            "dataset_to_index": self.n_frames + length,
        }
        stats = {}
        for key in self.video_keys:
            if key not in self.videos:
                height, width = self.features[key]["shape"][:2]
                path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=index)
                self.videos[key] = _VideoEncoder(path, height, width, self.fps, self.codec, self.crf)
            encoder = self.videos[key]
            start = encoder.frames / self.fps
            encoder.write(frames[key])
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = index
            row[f"videos/{key}/from_timestamp"] = start
            row[f"videos/{key}/to_timestamp"] = start + length / self.fps
        for key, ft in self.features.items():
            image = ft["dtype"] in ("image", "video")
            values = frames[key] if image else np.asarray(columns[key])
            stats[key] = _feature_stats(values, image)
        self.stats.append(stats)
        row["_task_index"] = task_index
        self.episodes.append(row)
        self.n_episodes += 1
        self.n_frames += length

    def _table(self, columns: dict):
        pa = self.pa
        arrays = []
        for key in self.data_keys:
            ft, value, kind = self.features[key], columns[key], self.schema.field(key).type
            if ft["dtype"] == "image":
                arrays.append(pa.array(value, type=kind))
            elif list(ft["shape"]) == [1]:
                arrays.append(pa.array(np.asarray(value).reshape(-1), type=kind))
            else:
                flat = pa.array(np.ascontiguousarray(value).reshape(-1), type=kind.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, ft["shape"][0]))
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def finish(self, tasks: list[str], robot_type: str | None) -> None:
        pa, pq = self.pa, self.pq
        self._close_file()
        self.finished = True
        rows = []
        for row, stats in zip(self.episodes, self.stats):
            row = dict(row)
            row["tasks"] = [tasks[row.pop("_task_index")]]
            for key, feature_stats in stats.items():
                for name, value in feature_stats.items():
                    row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            rows.append(row)
        path = self.root / EPISODES_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)
        write_tasks(self.root / TASKS_PATH, tasks)
        stats = _aggregate_stats(self.stats)
        stats_json = {k: {n: np.asarray(v).tolist() for n, v in s.items()} for k, s in stats.items()}
        (self.root / STATS_PATH).write_text(json.dumps(stats_json, indent=4))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": self.n_episodes,
            "total_frames": self.n_frames,
            "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{self.n_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": self.features,
        }
        (self.root / INFO_PATH).write_text(json.dumps(info, indent=4))


def write_tasks(path: Path, tasks: Sequence[str]) -> None:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index"}, index=Index(tasks, name="task"))``:
    lerobot reads it with pandas and looks tasks up by that index."""
    pa, pq = _arrow()
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())], metadata={"pandas": json.dumps(pandas_meta)}
    )
    table = pa.Table.from_arrays(
        [pa.array(range(len(tasks)), pa.int64()), pa.array(list(tasks))], schema=schema
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


# ------------------------------------------------------------------------------------ LeRobot -> HDF5


@dataclass
class LeRobotInfo:
    """A validated LeRobot dataset folder: its info.json, tasks, episodes and our reading of its keys."""

    root: Path
    info: dict
    tasks: dict[int, str]  # task_index -> instruction
    episodes: list[dict]  # the meta/episodes rows, without stats, in episode order
    cameras: dict[str, str]  # feature -> obs key
    lowdim: dict[str, list[tuple[str, slice | None]]]  # feature -> [(obs key, part of the vector)]
    spread: dict | None = None  # meta/spread.json, when we wrote the dataset
    extras: dict[str, str] = field(default_factory=dict)  # feature -> "states" | "rewards" | "dones"

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict:
        return self.info["features"]

    def obs_keys(self) -> list[str]:
        keys = list(self.cameras.values())
        keys += [key for parts in self.lowdim.values() for key, _ in parts]
        return keys


def _fail(path: Path, key: str | None, problem: str):
    raise LeRobotDatasetError(path, key, problem)


def _image_hw(info_path: Path, key: str, ft: dict) -> tuple[int, int]:
    shape, names = list(ft.get("shape") or []), ft.get("names") or []
    if len(shape) == 3 and shape[2] == 3 and (not names or names[2] in ("channel", "channels", "rgb")):
        return int(shape[0]), int(shape[1])
    if len(shape) == 3 and shape[0] == 3:
        return int(shape[1]), int(shape[2])
    _fail(
        info_path,
        f"features.{key}",
        f"shape {shape} (names {names}): not an RGB image (H, W, 3) or (3, H, W)",
    )


def _read_parquet(path: Path, columns: list[str] | None = None):
    _pa, pq = _arrow()
    if not path.is_file():
        _fail(path, None, "missing")
    try:
        return pq.read_table(path, columns=columns)
    except KeyError as exc:
        _fail(path, None, f"missing column {exc}")
    except Exception as exc:  # pyarrow's ArrowInvalid and friends: a truncated or foreign file
        _fail(path, None, f"not a readable parquet file: {' '.join(str(exc).split())}")


def read_tasks(root: Path) -> dict[int, str]:
    path = root / TASKS_PATH
    table = _read_parquet(path)
    meta = (table.schema.metadata or {}).get(b"pandas")
    index_names = json.loads(meta).get("index_columns", []) if meta else []
    names = [n for n in index_names if isinstance(n, str)] + ["task", "__index_level_0__"]
    column = next((n for n in names if n in table.column_names), None)
    if column is None or "task_index" not in table.column_names:
        _fail(path, None, f"columns {table.column_names}: want task_index and the task strings")
    return {
        int(i): str(t)
        for i, t in zip(table.column("task_index").to_pylist(), table.column(column).to_pylist())
    }


def read_lerobot_info(src: str | os.PathLike) -> LeRobotInfo:
    """Validate a LeRobot dataset folder (v3.0) and map its features onto our observation keys."""
    root = Path(src)
    if not root.is_dir():
        _fail(root, None, "not found" if not root.exists() else "not a folder")
    info_path = root / INFO_PATH
    if not info_path.is_file():
        _fail(root, None, f"not a LeRobot dataset (no {INFO_PATH})")
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        _fail(info_path, None, f"not valid JSON ({exc})")
    if not isinstance(info, dict):
        _fail(info_path, None, "not a JSON object")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        advice = (
            "; lerobot's `python -m lerobot.scripts.convert_dataset_v21_to_v30` converts it to v3.0"
            if version.startswith("v2")
            else ""
        )
        _fail(
            info_path, "codebase_version", f"{version or 'missing'}: spread reads LeRobot format v3.0{advice}"
        )
    for key, kind in (("features", dict), ("fps", int | float), ("data_path", str)):
        if not isinstance(info.get(key), kind):
            _fail(info_path, key, f"missing or not a {getattr(kind, '__name__', 'number')}")
    if info["fps"] <= 0:
        _fail(info_path, "fps", f"{info['fps']}: must be positive")
    features = info["features"]
    action = features.get(ACTION)
    if not isinstance(action, dict):
        _fail(info_path, f"features.{ACTION}", "missing: spread needs 7-d actions")
    if list(action.get("shape") or []) != [ACTION_DIM]:
        _fail(
            info_path,
            f"features.{ACTION}",
            f"shape {action.get('shape')}; spread's policies act in {ACTION_DIM}-d "
            "(x, y, z, roll, pitch, yaw, gripper)",
        )
    spread_meta = None
    if (root / SPREAD_PATH).is_file():
        try:
            spread_meta = json.loads((root / SPREAD_PATH).read_text())
        except json.JSONDecodeError as exc:
            _fail(root / SPREAD_PATH, None, f"not valid JSON ({exc})")
    cameras: dict[str, str] = {}
    lowdim: dict[str, list[tuple[str, slice | None]]] = {}
    ours = {name: key for key, name in (spread_meta or {}).get("obs", {}).items()}
    for key, ft in features.items():
        if not isinstance(ft, dict) or "dtype" not in ft:
            _fail(info_path, f"features.{key}", "not a feature (no dtype)")
        if ft["dtype"] in ("image", "video"):
            _image_hw(info_path, key, ft)
            if ft["dtype"] == "video" and not isinstance(info.get("video_path"), str):
                _fail(info_path, "video_path", f"missing, and {key} is a video")
            inverse = {name: obs for obs, name in CAMERA_FEATURES.items()}
            name = ours.get(key) or inverse.get(key) or FOREIGN_CAMERAS.get(key) or key.split(".")[-1]
            cameras[key] = name if is_image_key(name) else f"{name}_rgb"
        elif key.startswith(OBS_PREFIX):
            lowdim[key] = [(key[len(OBS_PREFIX) :], None)]
        elif key.startswith(("observation.states.", "observation.state.")):
            name = key.split(".", 2)[2]
            lowdim[key] = [(FOREIGN_LOWDIM.get(name, name), None)]
    if len(set(cameras.values())) != len(cameras):
        _fail(info_path, "features", f"cameras {sorted(cameras)} map to one observation key twice")
    if STATE in features and not lowdim:  # nothing finer: read observation.state itself
        shape = list(features[STATE].get("shape") or [])
        if shape == [8]:  # LeRobot's LIBERO port: eef position, axis-angle, gripper qpos
            lowdim[STATE] = [
                ("ee_pos", slice(0, 3)),
                ("ee_ori", slice(3, 6)),
                ("ee_states", slice(0, 6)),
                ("gripper_states", slice(6, 8)),
            ]
        else:
            lowdim[STATE] = [("state", None)]
    extras = {SIM_STATE: "states", REWARD: "rewards", DONE: "dones"}
    extras = {key: name for key, name in extras.items() if key in features}
    tasks = read_tasks(root)
    episodes_dir = root / "meta" / "episodes"
    files = sorted(episodes_dir.glob("*/*.parquet"))
    if not files:
        _fail(root, "meta/episodes", "missing: no episode metadata parquet files")
    episodes = []
    for path in files:
        table = _read_parquet(path)
        columns = [c for c in table.column_names if not c.startswith("stats/")]
        for needed in ("episode_index", "length", "data/chunk_index", "data/file_index"):
            if needed not in columns:
                _fail(path, needed, "missing column")
        episodes += table.select(columns).to_pylist()
    episodes.sort(key=lambda e: e["episode_index"])
    return LeRobotInfo(root, info, tasks, episodes, cameras, lowdim, spread_meta, extras)


class _FrameStream:
    """Frames of one mp4, decoded in order by the ffmpeg that imageio-ffmpeg ships; reopened when
    asked to go back."""

    def __init__(self, path: Path, height: int, width: int):
        self.path, self.shape = path, (height, width, 3)
        self.reader, self.position = None, 0

    def _open(self) -> None:
        import imageio_ffmpeg

        if not self.path.is_file():
            _fail(self.path, None, "missing (named by meta/episodes)")
        self.close()
        self.reader = imageio_ffmpeg.read_frames(
            str(self.path), pix_fmt="rgb24", output_params=["-fps_mode", "passthrough"]
        )
        try:
            meta = next(self.reader)
        except Exception as exc:  # imageio-ffmpeg's words for a file ffmpeg cannot open
            _fail(self.path, None, f"not a readable video: {' '.join(str(exc).split())[:300]}")
        width, height = meta["size"]
        if (height, width) != self.shape[:2]:
            _fail(
                self.path,
                None,
                f"{width}x{height} frames; meta/info.json says {self.shape[1]}x{self.shape[0]}",
            )
        self.position = 0

    def take(self, start: int, count: int, episode: int) -> np.ndarray:
        if self.reader is None or start < self.position:
            self._open()
        frames = []
        try:
            while self.position < start + count:
                raw = next(self.reader)
                if self.position >= start:
                    frames.append(np.frombuffer(raw, np.uint8).reshape(self.shape))
                self.position += 1
        except (StopIteration, RuntimeError, OSError):
            _fail(
                self.path,
                None,
                f"ends after {self.position} frames; episode {episode} needs frames "
                f"{start}..{start + count - 1}",
            )
        return np.stack(frames)

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()
            self.reader = None


def _column_array(path: Path, table, key: str, ft: dict, rows: np.ndarray) -> np.ndarray:
    """The rows of one numeric column as an (n, D) or (n,) array, checked against info.json's shape."""
    pa, _pq = _arrow()
    import pyarrow.compute as pc

    column = table.column(key).take(pa.array(rows)).combine_chunks()
    dtype = np.dtype(ft["dtype"])
    shape = list(ft.get("shape") or [1])
    kind = column.type
    if pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind) or pa.types.is_large_list(kind):
        lengths = np.asarray(pc.list_value_length(column).fill_null(0))
        if len(shape) != 1 or np.any(lengths != shape[0]):
            found = sorted(set(lengths.tolist()))
            _fail(path, key, f"rows hold {found} values; meta/info.json says shape {shape}")
        values = np.asarray(column.flatten().to_numpy(zero_copy_only=False))
        return values.reshape(len(rows), shape[0]).astype(dtype, copy=False)
    if shape != [1]:
        _fail(path, key, f"scalar rows; meta/info.json says shape {shape}")
    return np.asarray(column.to_numpy(zero_copy_only=False)).astype(dtype, copy=False)


def _decode_png(path: Path, key: str, cell: dict | None, hw: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    if not cell or not cell.get("bytes"):
        _fail(path, key, "an image without embedded bytes")
    image = np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
    if image.shape[:2] != hw:
        _fail(path, key, f"{image.shape[1]}x{image.shape[0]} image; meta/info.json says {hw[1]}x{hw[0]}")
    return image


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    if frames.shape[1:3] == (size, size):
        return frames
    resample = Image.Resampling.BILINEAR
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), resample)) for f in frames])


@dataclass
class _TaskPlan:
    task_index: int
    language: str
    name: str
    writer_kwargs: dict
    extra_attrs: dict
    rotate: bool
    demo_attrs: dict[int, dict]  # episode -> its HDF5 demo attributes (ours)


# the data attributes DemoWriter sets itself (or finalize() writes)
_WRITER_ATTRS = frozenset(
    "benchmark task_name language image_convention scripted benchmark_version env_name env_args "
    "problem_info num_demos total".split()
)


def _our_plan(meta: LeRobotInfo, index: int, language: str, entries: list[dict], bench) -> _TaskPlan:
    """The task's file as it was before we exported it (meta/spread.json); several source files of
    one instruction become one."""
    attrs = dict(entries[0]["attrs"])
    kwargs = {
        "benchmark": str(attrs.get("benchmark", "lerobot")),
        "task_name": str(attrs.get("task_name") or task_name_from_language(language)),
        "language": str(attrs.get("language") or language),
        "image_convention": attrs.get("image_convention") or "upright",
        "scripted": bool(attrs.get("scripted", False)),
        "benchmark_version": str(attrs.get("benchmark_version", "")),
        "env_name": attrs.get("env_name"),
    }
    for key in ("env_args", "problem_info"):
        kwargs[key] = attrs.get(key) if isinstance(attrs.get(key), dict) else None
    if bench is not None and kwargs["benchmark"] != bench.name:
        where = meta.root / SPREAD_PATH
        _fail(
            where, None, f"task {language!r} was exported from {kwargs['benchmark']} demos, not {bench.name}"
        )
    demo_attrs = {}
    for entry in entries:
        first, _end = entry["episodes"]
        demo_attrs.update({first + i: a for i, a in enumerate(entry.get("demo_attrs", []))})
    extra = {k: v for k, v in attrs.items() if k not in _WRITER_ATTRS}
    rotate = bool(entries[0].get("rotated_180"))
    return _TaskPlan(index, language, kwargs["task_name"], kwargs, extra, rotate, demo_attrs)


def _plans(meta: LeRobotInfo, bench, only: set[int] | None) -> dict[int, _TaskPlan]:
    """One HDF5 file per task: name, attributes and orientation (ours from meta/spread.json, a
    foreign dataset's from the benchmark's task of the same instruction, else from the instruction)."""
    ours: dict[int, list[dict]] = {}
    for entry in (meta.spread or {}).get("files", []):
        ours.setdefault(entry["task_index"], []).append(entry)
    bench_tasks = {}
    if bench is not None:
        bench_tasks = {_normalize(bench.task(k).language): bench.task(k) for k in range(bench.n_tasks)}
    plans: dict[int, _TaskPlan] = {}
    used: set[str] = set()
    skipped = []
    for index, language in sorted(meta.tasks.items()):
        if only is not None and index not in only:
            continue
        if index in ours:
            plans[index] = _our_plan(meta, index, language, ours[index], bench)
            continue
        task = bench_tasks.get(_normalize(language))
        if bench is not None and task is None:
            skipped.append(language)
            continue
        name = task.name if task is not None else task_name_from_language(language)
        if name in used:
            name = f"{name}_{index}"
        used.add(name)
        convention = bench.image_convention if bench is not None else "upright"
        kwargs = {
            "benchmark": bench.name if bench is not None else "lerobot",
            "task_name": name,
            "language": task.language if task is not None else language,
            "image_convention": convention,
            "scripted": False,
            "benchmark_version": bench.version if bench is not None else "",
            "env_name": bench.name if bench is not None else "lerobot",
            "problem_info": {"lerobot_dataset": meta.root.name, "lerobot_task_index": index},
        }
        plans[index] = _TaskPlan(index, language, name, kwargs, {}, convention == "flipped", {})
    if skipped:
        warnings.warn(
            f"{meta.root}: skipped {len(skipped)} task(s) that {bench.name} does not have, "
            f"e.g. {skipped[0]!r}",
            stacklevel=3,
        )
    return plans


def lerobot_to_hdf5(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    benchmark: str | None = None,
    image_size: int | None = None,
    force: bool = False,
    progress: bool = False,
    tasks: Iterable[int] | None = None,
) -> list[Path]:
    """Write the LeRobot dataset ``src`` as one ``<task_name>_demo.hdf5`` per task into ``dst``.

    ``benchmark``: name the files after that benchmark's tasks of the same instruction (others are
    skipped with a warning), record it in their attributes and orient images as its env renders them.
    ``image_size``: resize camera frames to image_size x image_size. ``tasks``: only these task
    indices of the dataset. Returns the files in task-index order.
    """
    from spread.benchmarks import get_benchmark

    bench = get_benchmark(benchmark) if benchmark else None
    meta = read_lerobot_info(src)
    plans = _plans(meta, bench, set(tasks) if tasks is not None else None)
    if not plans:
        _fail(meta.root, None, "no task to convert" + (f" for {bench.name}" if bench else ""))
    dst = Path(dst)
    if dst.exists() and not dst.is_dir():
        _fail(dst, None, "not a folder")
    dst.mkdir(parents=True, exist_ok=True)
    targets = {i: dst / demo_file_name(plan.name) for i, plan in plans.items()}
    for path in targets.values():
        if path.exists() and not force:
            _fail(path, None, "already exists (pass --force to replace it)")
    writers: dict[int, DemoWriter] = {}
    done: list[Path] = []
    try:
        for index, plan in plans.items():
            writers[index] = DemoWriter(targets[index], **plan.writer_kwargs, resume=False)
        for episode, arrays in _episodes(meta, set(plans), image_size, progress):
            plan = plans[arrays.pop("task_index")]
            obs = arrays["obs"]
            if plan.rotate:
                for key in meta.cameras.values():
                    obs[key] = np.ascontiguousarray(obs[key][:, ::-1, ::-1])
            writers[plan.task_index].append(
                arrays["actions"],
                obs,
                arrays.get("states"),
                arrays.get("rewards"),
                arrays.get("dones"),
                **plan.demo_attrs.get(episode, {}),
            )
        for index, writer in writers.items():
            if writer.n_demos == 0:
                _fail(meta.root, None, f"task {plans[index].language!r} has no episodes")
        for index, writer in writers.items():
            path = writer.finalize()
            if plans[index].extra_attrs:
                with h5py.File(path, "a") as handle:
                    for key, value in plans[index].extra_attrs.items():
                        handle["data"].attrs[key] = json.dumps(value) if isinstance(value, dict) else value
            done.append(path)
    except BaseException:
        for writer in writers.values():
            writer.close()
            if writer.partial.exists():
                writer.partial.unlink()
        raise
    return done


def _episodes(meta: LeRobotInfo, keep: set[int], image_size: int | None, progress: bool):
    """(episode index, arrays) per episode of a kept task, data file by data file."""
    from tqdm.auto import tqdm

    features = meta.features
    root = meta.root
    video_keys = [k for k in meta.cameras if features[k]["dtype"] == "video"]
    image_keys = [k for k in meta.cameras if features[k]["dtype"] == "image"]
    numeric = list(meta.lowdim) + [ACTION] + list(meta.extras)
    streams: dict[str, _FrameStream] = {}
    by_file: dict[tuple[int, int], list[dict]] = {}
    for episode in meta.episodes:
        by_file.setdefault((episode["data/chunk_index"], episode["data/file_index"]), []).append(episode)
    bar = tqdm(total=len(meta.episodes), desc="episodes", disable=not progress)
    try:
        for (chunk, index), episodes in sorted(by_file.items()):
            path = root / meta.info["data_path"].format(chunk_index=chunk, file_index=index)
            table = _read_parquet(path)
            for key in numeric + image_keys + ["episode_index", "frame_index", "task_index"]:
                if key not in table.column_names:
                    _fail(path, key, "missing column (meta/info.json lists it)")
            episode_column = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False))
            frame_column = np.asarray(table.column("frame_index").to_numpy(zero_copy_only=False))
            for episode in episodes:
                number, length = int(episode["episode_index"]), int(episode["length"])
                rows = np.flatnonzero(episode_column == number)
                rows = rows[np.argsort(frame_column[rows], kind="stable")]
                if len(rows) != length:
                    _fail(
                        path,
                        "episode_index",
                        f"episode {number} has {len(rows)} rows; meta/episodes says {length}",
                    )
                if not np.array_equal(frame_column[rows], np.arange(length)):
                    _fail(path, "frame_index", f"episode {number}'s frames are not 0..{length - 1}")
                task_ids = set(np.asarray(table.column("task_index").take(rows).to_numpy()).tolist())
                if len(task_ids) != 1:
                    _fail(
                        path,
                        "task_index",
                        f"episode {number} has tasks {sorted(task_ids)}; an HDF5 file holds one instruction",
                    )
                task_index = task_ids.pop()
                if task_index not in meta.tasks:
                    _fail(path, "task_index", f"episode {number}'s task {task_index} is not in {TASKS_PATH}")
                bar.update(1)
                if task_index not in keep:
                    continue
                arrays = _episode_arrays(meta, path, table, rows, episode, streams, video_keys, image_keys)
                if image_size:
                    for key in meta.cameras.values():
                        arrays["obs"][key] = _resize(arrays["obs"][key], image_size)
                arrays["task_index"] = task_index
                yield number, arrays
    finally:
        bar.close()
        for stream in streams.values():
            stream.close()


def _episode_arrays(meta, path, table, rows, episode, streams, video_keys, image_keys) -> dict:
    features, fps = meta.features, meta.fps
    number, length = int(episode["episode_index"]), len(rows)
    obs: dict[str, np.ndarray] = {}
    actions = _column_array(path, table, ACTION, features[ACTION], rows).astype(np.float32)
    if not np.all(np.isfinite(actions)):
        _fail(path, ACTION, f"episode {number} has NaN or infinite actions")
    for key, parts in meta.lowdim.items():
        values = _column_array(path, table, key, features[key], rows)
        values = values.reshape(length, -1)
        for name, part in parts:
            obs[name] = np.ascontiguousarray(values[:, part] if part is not None else values)
    for key in image_keys:
        hw = _image_hw(meta.root / INFO_PATH, key, features[key])
        cells = table.column(key).take(_arrow()[0].array(rows)).to_pylist()
        obs[meta.cameras[key]] = np.stack([_decode_png(path, key, cell, hw) for cell in cells])
    if video_keys:
        stamps = _column_array(
            path, table, "timestamp", features.get("timestamp", DEFAULT_FEATURES["timestamp"]), rows
        )
        if not np.allclose(stamps, np.arange(length) / fps, atol=0.5 / fps):
            _fail(path, "timestamp", f"episode {number}'s timestamps are not frame_index / fps ({fps})")
    for key in video_keys:
        for part in ("chunk_index", "file_index", "from_timestamp"):
            if f"videos/{key}/{part}" not in episode:
                _fail(meta.root / EPISODES_PATH, f"videos/{key}/{part}", "missing column")
        video_path = meta.root / meta.info["video_path"].format(
            video_key=key,
            chunk_index=episode[f"videos/{key}/chunk_index"],
            file_index=episode[f"videos/{key}/file_index"],
        )
        if key not in streams or streams[key].path != video_path:
            if key in streams:
                streams[key].close()
            streams[key] = _FrameStream(video_path, *_image_hw(meta.root / INFO_PATH, key, features[key]))
        start = round(float(episode[f"videos/{key}/from_timestamp"]) * fps)
        obs[meta.cameras[key]] = streams[key].take(start, length, number)
    out = {"actions": actions, "obs": obs}
    for key, name in meta.extras.items():
        values = _column_array(path, table, key, features[key], rows)
        if name == "states":
            out["states"] = values.reshape(length, -1).astype(np.float64)
        else:
            flat = values.reshape(length)
            binary = np.all((flat == 0) | (flat == 1))
            out[name] = flat.astype(np.uint8) if binary else flat.astype(np.float32)
    return out


# ------------------------------------------------------------------------ training from a LeRobot folder


def default_cache_dir() -> Path:
    """Where converted LeRobot datasets live: $SPREAD_CACHE_DIR, else $XDG_CACHE_HOME/spread, else
    ~/.cache/spread."""
    if os.environ.get("SPREAD_CACHE_DIR"):
        return Path(os.environ["SPREAD_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "spread"


def _fingerprint(root: Path) -> str:
    """Changes when the dataset does: info.json's text and every parquet and video file's size and time."""
    digest = hashlib.sha256((root / INFO_PATH).read_bytes())
    for path in sorted(root.rglob("*")):
        if path.suffix in (".parquet", ".mp4", ".json") and path.is_file():
            stat = path.stat()
            digest.update(f"{path.relative_to(root)}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()


def lerobot_demo_files(
    bench,
    src: str | os.PathLike,
    tasks: Sequence[int],
    num_demos: int,
    image_size: int,
    cache_dir: str | os.PathLike | None = None,
) -> list[Path]:
    """The demo files of ``tasks`` from the LeRobot dataset ``src``, converted on first use into
    ``<cache>/lerobot/<name>-<hash>/<benchmark>_<size>px[_v<version>]`` and reused while the dataset is
    unchanged. Episodes map to the benchmark's tasks by instruction."""
    from spread.benchmarks import demo_cache_name
    from spread.files import waiting_lock

    root = Path(src).expanduser()
    meta = read_lerobot_info(root)
    missing = [key for key in OBS_KEYS if key not in meta.obs_keys()]
    if missing:
        hint = ""
        if "joint_states" in missing and STATE in meta.lowdim:
            hint = " (LeRobot's LIBERO port keeps only an 8-d end-effector state)"
        _fail(
            root / INFO_PATH,
            "features",
            f"no feature for {', '.join(missing)}{hint}; spread's policy reads "
            f"{', '.join(OBS_KEYS)} (exported as {', '.join(CAMERA_FEATURES.values())} and "
            f"{OBS_PREFIX}<key>)",
        )
    wanted = {_normalize(bench.task(k).language): k for k in tasks}
    found = {_normalize(text): index for index, text in meta.tasks.items()}
    lacking = [k for text, k in wanted.items() if text not in found]
    if lacking:
        k = lacking[0]
        _fail(
            root,
            None,
            f"has no episodes of {bench.name} task {k} ({bench.task(k).language!r}); its "
            f"{len(meta.tasks)} task(s) include {next(iter(meta.tasks.values()))!r}",
        )
    tag = hashlib.sha1(str(root.resolve()).encode()).hexdigest()[:10]
    base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = base / "lerobot" / f"{root.resolve().name}-{tag}" / demo_cache_name(bench.name, image_size)
    keep = sorted(found[text] for text in wanted)
    stamp = folder / "source.json"
    want = {"dataset": str(root.resolve()), "fingerprint": _fingerprint(root), "tasks": keep}
    with waiting_lock(
        folder.parent / f"{folder.name}.lock", f"waiting for another process converting {root}"
    ):
        if not (stamp.is_file() and json.loads(stamp.read_text()) == want):
            if stamp.exists():
                stamp.unlink()
            for old in folder.glob("*.hdf5*"):
                old.unlink()
            lerobot_to_hdf5(root, folder, benchmark=bench.name, image_size=image_size, tasks=keep, force=True)
            stamp.write_text(json.dumps(want, indent=2) + "\n")
    paths = [folder / demo_file_name(bench.task(k).name) for k in tasks]
    for path, k in zip(paths, tasks):
        if not path.is_file():
            _fail(path, None, f"missing after converting {root} for {bench.name} task {k}")
        info = inspect_demo_file(path)
        version = info.attrs.get("benchmark_version", "")
        if version != bench.version:
            _fail(
                path,
                "data.attrs[benchmark_version]",
                f"{root} holds demos of {bench.name} version {version!r}, not {bench.version!r}; "
                "record and export them again",
            )
        if info.n_demos < num_demos:
            _fail(
                root,
                None,
                f"has {info.n_demos} episode(s) of {bench.name} task {k} "
                f"({bench.task(k).language!r}); {num_demos} asked for (data.n_demos / --num-demos)",
            )
    return paths
