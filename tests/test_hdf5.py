"""LIBERO-layout demo files: round trip, attributes, atomic finalize, resume, and errors naming file + key."""

from __future__ import annotations

import errno
import json
import os

import h5py
import numpy as np
import pytest

from spread.data.hdf5 import (
    DemoFileError,
    DemoWriter,
    inspect_demo_file,
    partial_path,
    read_task_demos,
)


def make_episode(length: int, seed: int, image_size: int = 8):
    rng = np.random.default_rng(seed)
    obs = {
        "agentview_rgb": rng.integers(0, 256, (length, image_size, image_size, 3), dtype=np.uint8),
        "eye_in_hand_rgb": rng.integers(0, 256, (length, image_size, image_size, 3), dtype=np.uint8),
        "joint_states": rng.normal(size=(length, 4)).astype(np.float32),
        "gripper_states": rng.normal(size=(length, 2)).astype(np.float32),
        "object_pos": rng.normal(size=(length, 3)).astype(np.float32),
    }
    actions = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
    states = rng.normal(size=(length, 11))
    return actions, obs, states


def new_writer(path, **kw):
    return DemoWriter(path, benchmark="toy", task_name="pick_it", language="pick it up", **kw)


def write_file(path, lengths=(5, 7, 3)):
    episodes = [make_episode(n, seed) for seed, n in enumerate(lengths)]
    with new_writer(path) as writer:
        for actions, obs, states in episodes:
            writer.append(actions, obs, states, attempt=len(episodes))
        writer.finalize()
    return episodes


def test_round_trip_and_attributes(tmp_path):
    path = tmp_path / "pick_it_demo.hdf5"
    episodes = write_file(path)
    demos = read_task_demos(path, obs_keys=("agentview_rgb", "eye_in_hand_rgb", "joint_states", "object_pos"))
    assert demos.n_demos == 3 and demos.lengths == [5, 7, 3]
    assert demos.language == "pick it up"
    for i, (actions, obs, states) in enumerate(episodes):
        np.testing.assert_array_equal(demos.actions[i], actions)
        np.testing.assert_array_equal(demos.obs["agentview_rgb"][i], obs["agentview_rgb"])
        np.testing.assert_array_equal(demos.obs["object_pos"][i], obs["object_pos"])
        np.testing.assert_array_equal(demos.states[i], states)
    assert demos.attrs["num_demos"] == 3 and demos.attrs["total"] == 15
    assert demos.attrs["problem_info"]["language_instruction"] == "pick it up"
    assert demos.attrs["env_args"]["env_name"] == "toy"
    assert demos.attrs["image_convention"] == "upright" and demos.attrs["scripted"] is True
    with h5py.File(path, "r") as f:
        demo = f["data/demo_1"]
        assert demo.attrs["num_samples"] == 7
        np.testing.assert_array_equal(demo.attrs["init_state"], episodes[1][2][0])
        np.testing.assert_array_equal(demo["dones"][()], [0, 0, 0, 0, 0, 0, 1])
        assert demo["rewards"].dtype == np.uint8 and demo["obs/agentview_rgb"].dtype == np.uint8
        json.loads(f["data"].attrs["problem_info"])  # stored as a JSON string, like LIBERO


def test_finalize_is_atomic(tmp_path):
    path = tmp_path / "pick_it_demo.hdf5"
    writer = new_writer(path)
    writer.append(*make_episode(4, 0))
    assert not path.exists() and partial_path(path).exists()
    writer.finalize()
    assert path.exists() and not partial_path(path).exists()
    with pytest.raises(RuntimeError, match="finalized"):
        writer.append(*make_episode(4, 0))


def test_resume_keeps_complete_demos_and_drops_interrupted_one(tmp_path):
    path = tmp_path / "pick_it_demo.hdf5"
    writer = new_writer(path)
    for seed in range(2):
        writer.append(*make_episode(4, seed), attempt=seed)
    # an episode whose write was cut short: datasets but no num_samples
    writer._data.create_group("demo_2").create_dataset("actions", data=np.zeros((3, 7)))
    writer.close()
    writer = new_writer(path, resume=True)
    assert writer.n_demos == 2 and [a["attempt"] for a in writer.demo_attrs()] == [0, 1]
    writer.append(*make_episode(6, 9))
    writer.finalize()
    assert read_task_demos(path).lengths == [4, 4, 6]


def test_corrupt_partial_is_discarded_with_warning(tmp_path):
    path = tmp_path / "pick_it_demo.hdf5"
    partial_path(path).write_bytes(b"\x89HDF\r\n\x1a\n garbage")
    with pytest.warns(UserWarning, match="discarding"):
        writer = new_writer(path, resume=True)
    assert writer.n_demos == 0
    writer.close()


def test_writer_rejects_bad_episodes(tmp_path):
    writer = new_writer(tmp_path / "x_demo.hdf5")
    actions, obs, states = make_episode(4, 0)
    with pytest.raises(ValueError, match="actions must be"):
        writer.append(actions[:, :6], obs, states)
    with pytest.raises(ValueError, match="NaN"):
        writer.append(np.full((4, 7), np.nan), obs, states)
    with pytest.raises(ValueError, match="obs/joint_states has"):
        writer.append(actions, {**obs, "joint_states": obs["joint_states"][:3]}, states)
    with pytest.raises(ValueError, match="uint8"):
        writer.append(actions, {**obs, "agentview_rgb": obs["agentview_rgb"].astype(np.float32)}, states)
    with pytest.raises(ValueError, match="no demos"):
        writer.finalize()
    with pytest.raises(ValueError, match="image_convention"):
        new_writer(tmp_path / "y_demo.hdf5", image_convention="sideways")


def assert_names(excinfo, path, key):
    assert str(path) in str(excinfo.value)
    if key is not None:
        assert key in str(excinfo.value) and excinfo.value.key == key


def test_missing_and_foreign_and_corrupt_files(tmp_path):
    missing = tmp_path / "nope.hdf5"
    with pytest.raises(DemoFileError, match="not found") as excinfo:
        read_task_demos(missing)
    assert_names(excinfo, missing, None)

    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"this is not hdf5" * 10)
    with pytest.raises(DemoFileError, match="not a readable HDF5") as excinfo:
        read_task_demos(garbage)
    assert_names(excinfo, garbage, None)

    foreign = tmp_path / "foreign.hdf5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("images", data=np.zeros(3))
    with pytest.raises(DemoFileError) as excinfo:
        read_task_demos(foreign)
    assert_names(excinfo, foreign, "data")


def test_truncated_file(tmp_path):
    path = tmp_path / "pick_it_demo.hdf5"
    write_file(path, lengths=(40, 40))
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DemoFileError, match="truncated|corrupt") as excinfo:
        read_task_demos(path)
    assert str(path) in str(excinfo.value)


@pytest.mark.parametrize(
    ("mutate", "key", "message"),
    [
        (
            lambda f: f["data/demo_1/obs"].__delitem__("joint_states"),
            "data/demo_1/obs/joint_states",
            "missing",
        ),
        (lambda f: f["data/demo_0"].__delitem__("actions"), "data/demo_0/actions", "missing"),
        (lambda f: f["data/demo_0"].__delitem__("obs"), "data/demo_0/obs", "missing"),
        (
            lambda f: (
                f["data/demo_2"].__delitem__("actions"),
                f["data/demo_2"].create_dataset("actions", data=np.zeros((3, 6))),
            ),
            "data/demo_2/actions",
            r"\(T, 7\)",
        ),
        (
            lambda f: (
                f["data/demo_0/obs"].__delitem__("gripper_states"),
                f["data/demo_0/obs"].create_dataset("gripper_states", data=np.zeros((4, 2))),
            ),
            "data/demo_0/obs/gripper_states",
            "4 steps",
        ),
        (
            lambda f: (
                f["data/demo_0/obs"].__delitem__("agentview_rgb"),
                f["data/demo_0/obs"].create_dataset("agentview_rgb", data=np.zeros((5, 8, 8, 3))),
            ),
            "data/demo_0/obs/agentview_rgb",
            "uint8",
        ),
        (
            lambda f: (
                f["data/demo_1/obs"].__delitem__("eye_in_hand_rgb"),
                f["data/demo_1/obs"].create_dataset("eye_in_hand_rgb", data=np.zeros((7, 4, 4, 3), np.uint8)),
            ),
            "data/demo_1/obs/eye_in_hand_rgb",
            "differs",
        ),
        (lambda f: f["data/demo_0/actions"].__setitem__((0, 0), np.nan), "data/demo_0/actions", "NaN"),
        (
            lambda f: f["data/demo_1/obs/joint_states"].__setitem__((2, 1), np.inf),
            "data/demo_1/obs/joint_states",
            "NaN",
        ),
        (
            lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 9),
            "data/demo_0.attrs[num_samples]",
            "9 != 5",
        ),
        (
            lambda f: f["data"].attrs.__setitem__("problem_info", "{not json"),
            "data.attrs[problem_info]",
            "JSON",
        ),
        (
            lambda f: (
                f["data"].attrs.__delitem__("language"),
                f["data"].attrs.__setitem__("problem_info", "{}"),
            ),
            "data.attrs[problem_info]",
            "language",
        ),
        (
            lambda f: f["data"].attrs.__setitem__("image_convention", "sideways"),
            "data.attrs[image_convention]",
            "sideways",
        ),
        (lambda f: [f["data"].__delitem__(n) for n in ("demo_0", "demo_1", "demo_2")], "data", "no demo"),
    ],
)
def test_malformed_files_name_the_key(tmp_path, mutate, key, message):
    path = tmp_path / "pick_it_demo.hdf5"
    write_file(path)
    with h5py.File(path, "a") as f:
        mutate(f)
    with pytest.raises(DemoFileError, match=message) as excinfo:
        read_task_demos(path)
    assert_names(excinfo, path, key)


def make_official_like_file(path):
    """A file laid out exactly as LIBERO's create_dataset.py writes it (no attributes of ours)."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": "pick up the ketchup and place it in the basket",
            }
        )
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
        for i in (0, 1, 10, 2):  # LIBERO sorts demos numerically
            actions, obs, states = make_episode(3 + i, i)
            demo = data.create_group(f"demo_{i}")
            obs_group = demo.create_group("obs")
            for key in ("agentview_rgb", "eye_in_hand_rgb", "gripper_states", "joint_states"):
                obs_group.create_dataset(key, data=obs[key])
            obs_group.create_dataset("ee_pos", data=np.zeros((3 + i, 3)))
            demo.create_dataset("actions", data=actions.astype(np.float64))
            demo.create_dataset("states", data=states)
            demo.create_dataset("rewards", data=np.zeros(3 + i, np.uint8))
            demo.create_dataset("dones", data=np.zeros(3 + i, np.uint8))
            demo.attrs["num_samples"] = 3 + i
        data.attrs["num_demos"] = 4
        data.attrs["total"] = 4 * 3 + 13


def test_reads_official_libero_layout(tmp_path):
    path = tmp_path / "pick_up_the_ketchup_and_place_it_in_the_basket_demo.hdf5"
    make_official_like_file(path)
    demos = read_task_demos(path, obs_keys=("agentview_rgb", "joint_states", "ee_pos"))
    assert demos.language == "pick up the ketchup and place it in the basket"
    assert demos.demo_names == ["demo_0", "demo_1", "demo_2", "demo_10"]
    assert demos.lengths == [3, 4, 5, 13]
    assert demos.actions[0].dtype == np.float32 and demos.image_convention is None
    info = inspect_demo_file(path)
    assert info.n_demos == 4 and info.obs_shapes["agentview_rgb"] == (8, 8, 3)


def test_partial_of_another_task_is_discarded(tmp_path):
    path = tmp_path / "pick_it_demo.hdf5"
    other = DemoWriter(path, benchmark="toy", task_name="other_task", language="x")
    other.append(*make_episode(3, 0))
    other.close()
    with pytest.warns(UserWarning, match="other_task"):
        writer = new_writer(path, resume=True)
    assert writer.n_demos == 0
    writer.close()


def test_demo_file_error_survives_pickling(tmp_path):
    import pickle

    error = pickle.loads(pickle.dumps(DemoFileError(tmp_path / "f.hdf5", "data/demo_0/actions", "missing")))
    assert error.key == "data/demo_0/actions" and "f.hdf5 [data/demo_0/actions]: missing" in str(error)


# ------------------------------------------------------------------ a full disk (issue 38)
# HDF5 does not survive a write the disk refuses (tracebacks from deallocators, then a segfault), so
# the writer allocates a demo's room before h5py writes it: these check that room is enough, that
# none of it is left behind, and that a disk without it is one DiskFullError that keeps every demo.


def test_the_room_a_demo_asks_for_bounds_what_it_adds_to_the_file(tmp_path):
    from spread.data.hdf5 import HEADROOM, demo_bytes

    path = tmp_path / "pick_it_demo.hdf5"
    rng = np.random.default_rng(0)
    with new_writer(path) as writer:
        # incompressible images (gzip only adds), long and one-step episodes, enough demos to grow
        # the group's index and heap
        for i in range(120):
            length = int(rng.choice([1, 2, 17, 40, 130])) if i % 3 else 1
            actions, obs, states = make_episode(length, i, image_size=int(rng.choice([8, 32])))
            arrays = {f"obs/{k}": v for k, v in obs.items()}
            arrays.update(states=states, rewards=np.zeros(length, np.uint8), dones=np.zeros(length, np.uint8))
            before = writer._file.id.get_filesize()
            writer.append(actions, obs, states, attempt=i)
            grown = writer._file.id.get_filesize() - before
            assert grown <= demo_bytes(actions, arrays), (i, length, grown, demo_bytes(actions, arrays))
            assert writer.partial.stat().st_size == writer._file.id.get_filesize()  # the rest given back
        before = writer._file.id.get_filesize()
        writer.finalize()
    assert path.stat().st_size - before <= HEADROOM
    assert inspect_demo_file(path, obs_keys=()).n_demos == 120


def failing_fallocate(monkeypatch, after: int, code: int = errno.ENOSPC):
    """``os.posix_fallocate`` as on a disk with room for ``after`` calls (the writer's open is one)."""
    real, calls = os.posix_fallocate, []

    def fallocate(fd, offset, length):
        calls.append(length)
        if len(calls) > after:
            raise OSError(code, os.strerror(code))
        return real(fd, offset, length)

    monkeypatch.setattr(os, "posix_fallocate", fallocate)
    return calls


def test_a_full_disk_is_one_error_before_h5py_writes_and_the_partial_keeps_every_demo(tmp_path, monkeypatch):
    from spread.files import DiskFullError

    path = tmp_path / "pick_it_demo.hdf5"
    episodes = [make_episode(n, seed) for seed, n in enumerate((5, 7, 3))]
    failing_fallocate(monkeypatch, after=3)  # the open and two demos
    with new_writer(path) as writer:
        for actions, obs, states in episodes[:2]:
            writer.append(actions, obs, states)
        size = writer.partial.stat().st_size
        with pytest.raises(DiskFullError) as err:
            writer.append(*episodes[2])
        assert writer.partial.stat().st_size == size  # nothing written
    message = str(err.value)
    full = "the disk is full (No space left on device)"
    assert message.startswith(f"cannot write {partial_path(path)}: {full}; "), message
    assert "its 2 finished demo(s) are kept in it, and the same command resumes after them" in message
    monkeypatch.undo()
    with new_writer(path, resume=True) as writer:  # with room: every demo kept
        assert writer.n_demos == 2
        writer.append(*episodes[2])
        writer.finalize()
    demos = read_task_demos(path, obs_keys=("agentview_rgb",))
    assert all(np.array_equal(a, e[0]) for a, e in zip(demos.actions, episodes, strict=True))


@pytest.mark.parametrize("where", ["new file", "resumed file", "finalize"])
def test_a_full_disk_at_open_or_finalize_keeps_what_was_recorded(tmp_path, monkeypatch, where):
    from spread.files import DiskFullError

    path = tmp_path / "pick_it_demo.hdf5"
    if where == "new file":
        failing_fallocate(monkeypatch, after=0)
        with pytest.raises(DiskFullError, match="no demo had been recorded in it yet"):
            new_writer(path)
        assert not partial_path(path).exists()  # an empty file would only hold space
        return
    writer = new_writer(path)
    writer.append(*make_episode(4, 0))
    if where == "resumed file":
        writer.close()
        failing_fallocate(monkeypatch, after=0)
        with pytest.raises(DiskFullError, match=r"its 1 finished demo\(s\) are kept in it"):
            new_writer(path, resume=True)
    else:
        failing_fallocate(monkeypatch, after=0)
        with pytest.raises(DiskFullError, match=r"its 1 finished demo\(s\) are kept in it"):
            writer.finalize()
        writer.close()
        assert not path.exists()
    monkeypatch.undo()
    with new_writer(path, resume=True) as writer:
        assert writer.n_demos == 1


def test_without_fallocate_the_free_space_is_checked(tmp_path, monkeypatch):
    from spread.files import DiskFullError

    path = tmp_path / "pick_it_demo.hdf5"
    failing_fallocate(monkeypatch, after=0, code=errno.EOPNOTSUPP)  # a file system without it
    with new_writer(path) as writer:
        writer.append(*make_episode(4, 0))
        stat = os.statvfs(tmp_path)
        small = type("Stat", (), {"f_bavail": 1, "f_frsize": stat.f_frsize})()
        monkeypatch.setattr(os, "statvfs", lambda _path: small)
        with pytest.raises(DiskFullError, match=r"its 1 finished demo\(s\) are kept in it"):
            writer.append(*make_episode(4, 1))


def test_a_file_size_limit_on_resume_is_one_error_and_keeps_the_partial(tmp_path, monkeypatch):
    from spread.files import DiskFullError, RunWriteError

    path = tmp_path / "pick_it_demo.hdf5"
    with new_writer(path) as writer:
        writer.append(*make_episode(4, 0))
    failing_fallocate(monkeypatch, after=0, code=errno.EFBIG)  # RLIMIT_FSIZE: not a full disk, still kept
    with pytest.raises(RunWriteError, match=r"File too large; its 1 finished demo\(s\) are kept") as err:
        new_writer(path, resume=True)
    assert not isinstance(err.value, DiskFullError)
    monkeypatch.undo()
    with new_writer(path, resume=True) as writer:
        assert writer.n_demos == 1
