"""`spread convert`: HDF5 demos <-> LeRobotDataset folders, the fixtures lerobot wrote and read, bad
input in one line, and training from a LeRobot folder."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="LeRobot datasets need pyarrow: pip install 'spread-lil[lerobot]'")
import pyarrow.parquet as pq  # noqa: E402

from spread import cli  # noqa: E402
from spread.benchmarks import get_benchmark  # noqa: E402
from spread.data.demos import record_demos  # noqa: E402
from spread.data.hdf5 import DemoFileError, read_task_demos  # noqa: E402
from spread.data.lerobot import (  # noqa: E402
    LeRobotDatasetError,
    hdf5_to_lerobot,
    lerobot_demo_files,
    lerobot_to_hdf5,
    read_lerobot_info,
)

FIXTURES = Path(__file__).parent / "fixtures" / "lerobot"
sys.path.insert(0, str(FIXTURES))
import make_fixtures  # noqa: E402  (lerobot itself is imported only inside its functions)

BENCH = "tabletop_object"
ALL_OBS = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos")
VIDEO_TOLERANCE = 8.0  # mean |error| (0-255) of AV1 at crf 30 on 32 px frames; measured 4.4-6.3
FRAME_TOLERANCE = 12.0  # the worst frame's mean error; measured 6.9 (a frame of another step: ~20+)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two tasks x two demos recorded by the project's recorder, as the smoke preset trains on them."""
    bench = get_benchmark(BENCH)
    out = tmp_path_factory.mktemp("demos")
    record_demos(
        bench, out, tasks=list(bench.task_orders()[0][:2]), num_demos=2, image_size=32, progress=False
    )
    return out


@pytest.fixture(scope="module")
def exported(demos, tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    return {
        "video": hdf5_to_lerobot(demos, root / "video", robot_type="panda"),
        "images": hdf5_to_lerobot(demos, root / "images", video=False, robot_type="panda"),
    }


def pairs(demos: Path, back: list[Path]):
    assert sorted(p.name for p in back) == sorted(p.name for p in demos.glob("*.hdf5"))
    for path in back:
        yield read_task_demos(demos / path.name, ALL_OBS), read_task_demos(path, ALL_OBS)


def test_image_round_trip_is_exact(demos, exported, tmp_path):
    back = lerobot_to_hdf5(exported["images"], tmp_path)
    for before, after in pairs(demos, back):
        assert (
            after.attrs == before.attrs
        )  # benchmark, task, language, convention, version, problem_info, ...
        assert after.lengths == before.lengths
        for key in ALL_OBS:
            for a, b in zip(after.obs[key], before.obs[key]):
                assert a.dtype == b.dtype and np.array_equal(a, b), key
        for a, b in zip(after.actions + after.states, before.actions + before.states):
            assert np.array_equal(a, b)
    for path in back:
        with h5py.File(path) as f, h5py.File(demos / path.name) as g:
            for name in g["data"]:
                new, old = f["data"][name], g["data"][name]
                assert dict(new.attrs).keys() == dict(old.attrs).keys()  # attempt, init_state, num_samples
                assert int(new.attrs["attempt"]) == int(old.attrs["attempt"])
                for key in ("rewards", "dones"):
                    assert new[key].dtype == old[key].dtype and np.array_equal(new[key][()], old[key][()])


def test_video_round_trip_keeps_numbers_exactly_and_images_within_codec_tolerance(demos, exported, tmp_path):
    back = lerobot_to_hdf5(exported["video"], tmp_path)
    for before, after in pairs(demos, back):
        assert after.attrs == before.attrs
        for key in ("joint_states", "gripper_states", "ee_pos"):
            assert all(np.array_equal(a, b) for a, b in zip(after.obs[key], before.obs[key]))
        assert all(
            np.array_equal(a, b) for a, b in zip(after.actions + after.states, before.actions + before.states)
        )
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
            errors = np.concatenate(
                [
                    np.abs(a.astype(float) - b.astype(float)).mean(axis=(1, 2, 3))
                    for a, b in zip(after.obs[key], before.obs[key])
                ]
            )
            assert errors.mean() < VIDEO_TOLERANCE and errors.max() < FRAME_TOLERANCE, key


def test_export_has_lerobot_s_layout(exported):
    root = exported["video"]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and info["total_tasks"] == 2
    assert info["total_episodes"] == 4 and info["splits"] == {"train": "0:4"}
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert info["total_frames"] == data.num_rows
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").num_row_groups == 4  # one per episode
    assert data.column("index").to_pylist() == list(range(data.num_rows))
    features = info["features"]
    assert features["observation.images.image"]["dtype"] == "video"
    assert features["observation.images.image"]["shape"] == [32, 32, 3]
    assert features["observation.state"]["shape"] == [6]  # joint_states (4) + gripper_states (2)
    assert features["action"]["shape"] == [7]
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in episodes] == [
        e["dataset_to_index"] - e["dataset_from_index"] for e in episodes
    ]
    assert episodes[1]["videos/observation.images.image/from_timestamp"] == episodes[0]["length"] / 20
    for name in ("image", "wrist_image"):
        assert (root / f"videos/observation.images.{name}/chunk-000/file-000.mp4").stat().st_size > 0


def schemas(root: Path) -> dict:
    out = {}
    for path in sorted(root.rglob("*.parquet")):
        schema = pq.read_schema(path)
        metadata = schema.metadata or {}
        kept = {k: v for k, v in metadata.items() if k == b"huggingface"}
        if b"pandas" in metadata:  # how pandas (and so lerobot) finds the task strings: the index
            pandas = json.loads(metadata[b"pandas"])
            kept["pandas"] = (pandas["index_columns"], [c["name"] for c in pandas["columns"]])
        out[str(path.relative_to(root))] = (schema.remove_metadata(), kept)
    return out


def without_totals(info: dict) -> dict:
    return {k: v for k, v in info.items() if not k.startswith("total_") and k != "splits"}


def test_export_matches_the_fixture_lerobot_loaded(exported):
    """tests/fixtures/lerobot/spread_export was made the same way, and lerobot 0.4.4's LeRobotDataset
    loaded it (lerobot_load.json): a fresh export has its files, info.json and parquet schemas."""
    fixture, ours = FIXTURES / "spread_export", exported["video"]
    names = {str(p.relative_to(fixture)) for p in fixture.rglob("*") if p.is_file()} - {"lerobot_load.json"}
    assert {str(p.relative_to(ours)) for p in ours.rglob("*") if p.is_file()} == names
    info = json.loads((ours / "meta/info.json").read_text())
    assert without_totals(info) == without_totals(json.loads((fixture / "meta/info.json").read_text()))
    assert schemas(ours) == schemas(fixture)


def kind(arrow_type):
    return ("fixed_size_list", arrow_type.value_type) if hasattr(arrow_type, "list_size") else arrow_type


def test_export_matches_what_lerobot_itself_writes(exported):
    """The dataset lerobot's own writer made (made_by_lerobot): same info.json keys, default features,
    video info, and the same arrow types and episode columns where the two datasets share a feature."""
    lerobot, ours = FIXTURES / "made_by_lerobot", exported["video"]
    theirs_info = json.loads((lerobot / "meta/info.json").read_text())
    info = json.loads((ours / "meta/info.json").read_text())
    assert list(info) == list(theirs_info)
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key] == theirs_info["features"][key]
    video = "observation.images.image"
    assert info["features"][video]["info"].keys() == theirs_info["features"][video]["info"].keys()
    assert info["features"][video]["names"] == theirs_info["features"][video]["names"]
    for relative in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        mine, theirs = pq.read_schema(ours / relative), pq.read_schema(lerobot / relative)
        shared = [name for name in theirs.names if name in mine.names]
        assert len(shared) >= 5
        for name in shared:  # observation.state is 6-d here, 8-d there: the same kind of column
            assert kind(mine.field(name).type) == kind(theirs.field(name).type), (relative, name)
    episodes = pq.read_schema(lerobot / "meta/episodes/chunk-000/file-000.parquet").names
    mine = pq.read_schema(ours / "meta/episodes/chunk-000/file-000.parquet").names
    assert [n for n in episodes if not n.startswith("stats/") and "wrist" not in n] == [
        n for n in mine if not n.startswith("stats/") and "wrist" not in n
    ]
    their_hf = json.loads(
        pq.read_schema(lerobot / "data/chunk-000/file-000.parquet").metadata[b"huggingface"]
    )
    my_hf = json.loads(pq.read_schema(ours / "data/chunk-000/file-000.parquet").metadata[b"huggingface"])
    for key in ("action", "timestamp", "index", "task_index"):
        assert my_hf["info"]["features"][key] == their_hf["info"]["features"][key]


def test_reads_the_dataset_lerobot_wrote(tmp_path):
    """made_by_lerobot (LeRobot's LIBERO port keys; one camera as video, one as PNG) to HDF5."""
    paths = lerobot_to_hdf5(FIXTURES / "made_by_lerobot", tmp_path)
    assert [p.name for p in paths] == [
        "put_the_bowl_on_the_plate_demo.hdf5",
        "open_the_top_drawer_of_the_cabinet_demo.hdf5",
    ]
    by_task = {0: [0, 2], 1: [1]}  # episodes 0 and 2 hold task 0
    keys = ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "ee_states", "gripper_states")
    for task, path in enumerate(paths):
        demos = read_task_demos(path, keys)
        assert demos.language == make_fixtures.TASKS[task] and demos.attrs["image_convention"] == "upright"
        for i, episode in enumerate(by_task[task]):
            length = make_fixtures.EPISODES[episode][0]
            states, actions = zip(*(make_fixtures.values(episode, t) for t in range(length)))
            states = np.stack(states)
            assert np.array_equal(demos.actions[i], np.stack(actions))
            assert np.array_equal(
                demos.obs["ee_pos"][i], states[:, :3]
            )  # the port's [pos, axis-angle, gripper]
            assert np.array_equal(demos.obs["ee_ori"][i], states[:, 3:6])
            assert np.array_equal(demos.obs["gripper_states"][i], states[:, 6:])
            truth = [np.stack([make_fixtures.frame(episode, t, c) for t in range(length)]) for c in (0, 1)]
            assert np.array_equal(demos.obs["eye_in_hand_rgb"][i], truth[1])  # PNG: exact
            video_error = np.abs(demos.obs["agentview_rgb"][i].astype(float) - truth[0]).mean(axis=(1, 2, 3))
            assert video_error.max() < FRAME_TOLERANCE


@pytest.mark.parametrize("name", ["spread_export", "made_by_lerobot"])
def test_our_reader_sees_what_lerobot_saw(name, tmp_path):
    """lerobot_load.json is what LeRobotDataset returned for the fixture (make_fixtures.py check):
    frame and episode counts, tasks, actions, and the decoded pixels it hands a policy."""
    seen = json.loads((FIXTURES / name / "lerobot_load.json").read_text())
    meta = read_lerobot_info(FIXTURES / name)
    assert [e["length"] for e in meta.episodes] == seen["episode_lengths"]
    assert sorted(meta.tasks.values()) == sorted(seen["tasks"]) and meta.fps == seen["fps"]
    paths = lerobot_to_hdf5(FIXTURES / name, tmp_path)
    demos = [read_task_demos(p, ("agentview_rgb", "eye_in_hand_rgb")) for p in paths]
    assert sum(n for d in demos for n in d.lengths) == seen["frames"]
    assert sum(float(a.astype(np.float64).sum()) for d in demos for a in d.actions) == pytest.approx(
        seen["action_sum"]
    )
    for feature, key in (
        ("observation.images.image", "agentview_rgb"),
        ("observation.images.wrist_image", "eye_in_hand_rgb"),
    ):
        frames = np.concatenate([f for d in demos for f in d.obs[key]])
        assert frames.mean() / 255 == pytest.approx(seen["image_means"][feature], abs=1e-6)


def test_flipped_libero_images_are_rotated_as_lerobots_libero_port_stores_them(demos, tmp_path):
    source = tmp_path / "flipped"
    source.mkdir()
    original = sorted(demos.glob("*.hdf5"))[0]
    shutil.copy(original, source / original.name)
    with h5py.File(source / original.name, "a") as handle:
        handle["data"].attrs["image_convention"] = "flipped"
    root = hdf5_to_lerobot(source, tmp_path / "lerobot", video=False)
    first = pq.read_table(root / "data/chunk-000/file-000.parquet", columns=["observation.images.image"])
    import io

    from PIL import Image

    picture = np.asarray(Image.open(io.BytesIO(first.column(0)[0].as_py()["bytes"])))
    raw = read_task_demos(original).obs["agentview_rgb"][0][0]
    assert np.array_equal(picture, raw[::-1, ::-1])
    back = lerobot_to_hdf5(root, tmp_path / "back")
    assert np.array_equal(read_task_demos(back[0]).obs["agentview_rgb"][0][0], raw)


# ------------------------------------------------------------------------------ bad input, one line


def broken_copy(tmp_path: Path, edit) -> Path:
    root = tmp_path / "broken"
    shutil.copytree(FIXTURES / "spread_export", root)
    edit(root)
    return root


def edit_info(change):
    def edit(root):
        info_path = root / "meta/info.json"
        info = json.loads(info_path.read_text())
        change(info)
        info_path.write_text(json.dumps(info))

    return edit


def drop_column(name):
    def edit(root):
        path = root / "data/chunk-000/file-000.parquet"
        table = pq.read_table(path)
        pq.write_table(table.drop_columns([name]), path)

    return edit


def truncate_video(root):
    path = root / "videos/observation.images.wrist_image/chunk-000/file-000.mp4"
    path.write_bytes(path.read_bytes()[:200])


BROKEN = {
    "no info.json": (
        lambda root: (root / "meta/info.json").unlink(),
        "broken: not a LeRobot dataset (no meta/info.json)",
    ),
    "bad json": (lambda root: (root / "meta/info.json").write_text("{"), "info.json: not valid JSON"),
    "version 2.1": (
        edit_info(lambda info: info.update(codebase_version="v2.1")),
        "info.json [codebase_version]: v2.1: spread reads LeRobot format v3.0; lerobot's",
    ),
    "6-d actions": (
        edit_info(lambda info: info["features"]["action"].update(shape=[6])),
        "info.json [features.action]: shape [6]; spread's policies act in 7-d",
    ),
    "no action column": (drop_column("action"), "file-000.parquet [action]: missing column"),
    "state of the wrong size": (
        edit_info(lambda info: info["features"]["spread.obs.joint_states"].update(shape=[5])),
        "file-000.parquet [spread.obs.joint_states]: rows hold [4] values; meta/info.json says shape [5]",
    ),
    "truncated video": (truncate_video, "file-000.mp4: not a readable video"),
    "no tasks": (lambda root: (root / "meta/tasks.parquet").unlink(), "tasks.parquet: missing"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_dataset_is_one_line_naming_the_file(case, tmp_path):
    edit, expected = BROKEN[case]
    root = broken_copy(tmp_path, edit)
    with pytest.raises(LeRobotDatasetError) as err:
        lerobot_to_hdf5(root, tmp_path / "out")
    message = str(err.value)
    assert "\n" not in message and str(root) in message and expected in message, message
    assert not list((tmp_path / "out").glob("*.hdf5*"))  # no file, finished or partial, is left


def test_bad_hdf5_input_is_one_line(demos, tmp_path):
    with pytest.raises(DemoFileError, match="holds no .hdf5 demonstration files"):
        hdf5_to_lerobot(tmp_path, tmp_path / "out")
    with pytest.raises(DemoFileError, match="nothing.hdf5: not found"):
        hdf5_to_lerobot(tmp_path / "nothing.hdf5", tmp_path / "out")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    first, second = sorted(demos.glob("*.hdf5"))
    shutil.copy(first, mixed / first.name)
    shutil.copy(second, mixed / second.name)
    with h5py.File(mixed / second.name, "a") as handle:
        for demo in handle["data"].values():
            joints = demo["obs/joint_states"][()]
            del demo["obs/joint_states"]
            demo["obs/joint_states"] = np.concatenate([joints, joints], axis=1)
    with pytest.raises(
        DemoFileError, match=r"obs/joint_states\]: float32 \(8,\) per step; .*_demo.hdf5 has float32 \(4,\)"
    ):
        hdf5_to_lerobot(mixed, tmp_path / "out")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    with pytest.raises(LeRobotDatasetError, match=r"taken: already exists \(not an empty folder\)"):
        hdf5_to_lerobot(demos, taken)
    assert (taken / "notes.txt").read_text() == "mine"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


# ------------------------------------------------------------------------------ the command


def test_convert_command_both_ways(demos, tmp_path, capsys):
    out = tmp_path / "lerobot"
    assert (
        cli.main(["convert", str(demos), "--to", "lerobot", "--out", str(out), "--images", "--no-progress"])
        == 0
    )
    assert capsys.readouterr().out.strip() == str(out)
    assert (
        json.loads((out / "meta/info.json").read_text())["features"]["observation.images.image"]["dtype"]
        == "image"
    )
    back = tmp_path / "back"
    assert cli.main(["convert", str(out), "--to", "hdf5", "--out", str(back), "--no-progress"]) == 0
    printed = capsys.readouterr().out.split()
    assert sorted(Path(p).name for p in printed) == sorted(p.name for p in demos.glob("*.hdf5"))
    again = ["convert", str(out), "--to", "hdf5", "--out", str(back), "--no-progress"]
    assert cli.main(again) == 2  # the same again: refused, in one line
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("spread convert: error: ") and "already exists" in lines[0]


def test_convert_command_names_an_unknown_benchmark(tmp_path, capsys):
    source = str(FIXTURES / "made_by_lerobot")
    assert cli.main(["convert", source, "--to", "hdf5", "--out", str(tmp_path), "--benchmark", "nope"]) == 2
    assert "unknown benchmark 'nope'; choose from" in capsys.readouterr().err


# ------------------------------------------------------------------- training from a LeRobot folder


def test_training_reads_a_lerobot_folder_given_as_data_demo_dir(exported, demos, tmp_path, monkeypatch):
    import torch

    from spread.training import run_training

    torch.set_num_threads(1)
    monkeypatch.setenv("SPREAD_CACHE_DIR", str(tmp_path / "cache"))
    results = run_training(
        BENCH, "sequential", 0, tmp_path / "run", "smoke", [f"data.demo_dir={exported['video']}"]
    )
    assert results["status"] == "complete"
    converted = sorted((tmp_path / "cache" / "lerobot").glob("*/tabletop_object_32px*/*.hdf5"))
    assert sorted(p.name for p in converted) == sorted(p.name for p in demos.glob("*.hdf5"))
    for path in converted:
        assert (
            read_task_demos(path).actions[0].tolist()
            == read_task_demos(demos / path.name).actions[0].tolist()
        )


def test_a_converted_lerobot_folder_is_reused_until_it_changes(exported, tmp_path, monkeypatch):
    import spread.data.lerobot as engine

    bench = get_benchmark(BENCH)
    tasks = list(bench.task_orders()[0][:2])
    first = lerobot_demo_files(bench, exported["images"], tasks, 2, 32, cache_dir=tmp_path)
    calls, convert = [], engine.lerobot_to_hdf5
    monkeypatch.setattr(engine, "lerobot_to_hdf5", lambda *a, **k: calls.append(a) or convert(*a, **k))
    assert (
        lerobot_demo_files(bench, exported["images"], tasks, 2, 32, cache_dir=tmp_path) == first and not calls
    )
    again = lerobot_demo_files(bench, exported["images"], tasks, 2, 16, cache_dir=tmp_path)  # another size
    assert read_task_demos(again[0]).obs["agentview_rgb"][0].shape[1:] == (16, 16, 3) and len(calls) == 1
    info = exported["images"] / "meta/info.json"
    saved = info.read_text()
    try:
        info.write_text(saved.replace('"robot_type": "panda"', '"robot_type": "franka"'))
        assert lerobot_demo_files(bench, exported["images"], tasks, 2, 32, cache_dir=tmp_path) == first
        assert len(calls) == 2  # changed: converted again
    finally:
        info.write_text(saved)


def test_training_from_a_lerobot_folder_that_cannot_serve_is_one_line(exported, tmp_path):
    bench = get_benchmark(BENCH)
    tasks = list(bench.task_orders()[0][:2])
    with pytest.raises(
        LeRobotDatasetError, match="no feature for joint_states.*LIBERO port keeps only an 8-d"
    ):
        lerobot_demo_files(bench, FIXTURES / "made_by_lerobot", tasks, 1, 32, cache_dir=tmp_path)
    with pytest.raises(
        LeRobotDatasetError, match=r"has 2 episode\(s\) of tabletop_object task .* 3 asked for"
    ):
        lerobot_demo_files(bench, exported["images"], tasks, 3, 32, cache_dir=tmp_path)
    with pytest.raises(LeRobotDatasetError, match="has no episodes of tabletop_object task 5"):
        lerobot_demo_files(bench, exported["images"], [5], 1, 32, cache_dir=tmp_path)
    stale = tmp_path / "stale"
    shutil.copytree(exported["images"], stale)
    spread_meta = json.loads((stale / "meta/spread.json").read_text())
    for entry in spread_meta["files"]:
        entry["attrs"]["benchmark_version"] = "0"
    (stale / "meta/spread.json").write_text(json.dumps(spread_meta))
    with pytest.raises(
        LeRobotDatasetError, match=f"holds demos of tabletop_object version '0', not '{bench.version}'"
    ):
        lerobot_demo_files(bench, stale, tasks, 1, 32, cache_dir=tmp_path)
