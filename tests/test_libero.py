"""The real LIBERO benchmark: setup, suites, envs, image convention, fast reset, expert, data.

These run real LIBERO environments (slow on a CPU): envs are shared per module and images are
small. They skip, saying why, only when the libero extra is not installed.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from spread.benchmarks.libero.install import missing_extra_reason

_REASON = missing_extra_reason()
pytestmark = [pytest.mark.libero, pytest.mark.skipif(_REASON is not None, reason=str(_REASON))]

IMAGE = 32
OBJECT_IMAGE = 64  # the shared LIBERO-OBJECT env: large enough to locate objects in its pictures


@pytest.fixture(scope="module", autouse=True)
def _few_threads():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def object_bench():
    from spread.benchmarks import get_benchmark

    return get_benchmark("libero_object")


@pytest.fixture(scope="module")
def object_env(object_bench):
    env = object_bench.make_env(0, image_size=OBJECT_IMAGE)
    yield env
    env.close()


# ----------------------------------------------------------------------------------- setup
def test_import_writes_config_and_never_prompts(tmp_path):
    """A fresh process with no config and no usable stdin sets LIBERO up without asking."""
    env = dict(os.environ, SPREAD_LIBERO_CONFIG_DIR=str(tmp_path / "cfg"), HOME=str(tmp_path))
    env.pop("LIBERO_CONFIG_PATH", None)
    code = (
        "from spread.benchmarks.libero.install import ensure_libero\n"
        "import os\n"
        "assets = ensure_libero(('libero_object',))\n"
        "from libero.libero import get_assets_path, get_libero_path\n"
        "assert get_assets_path() == str(assets), get_assets_path()\n"
        "print(os.environ['LIBERO_CONFIG_PATH'], get_libero_path('bddl_files'))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "cfg" / "config.yaml").is_file()
    assert "bddl_files" in result.stdout.strip().splitlines()[-1]


def test_missing_assets_are_named(tmp_path, monkeypatch):
    from spread.benchmarks.libero import install

    monkeypatch.setenv("LIBERO_ASSETS", str(tmp_path / "nowhere"))
    with pytest.raises(install.LiberoSetupError, match="nowhere"):
        install.find_assets_dir()
    # an asset tree with every folder but a basket model whose mesh is absent
    for folder in install.ASSET_FOLDERS:
        (tmp_path / folder).mkdir()
    assert "folder textures/" not in install.missing_assets(tmp_path, "libero_object")
    basket = tmp_path / "stable_scanned_objects" / "basket"
    basket.mkdir()
    (basket / "basket.xml").write_text('<mujoco><asset><mesh file="visual/basket_vis.msh"/></asset></mujoco>')
    problems = install.missing_assets(tmp_path, "libero_object")
    assert any("basket_vis.msh" in p and "basket.xml" in p for p in problems)
    with pytest.raises(install.LiberoSetupError, match="basket_vis.msh"):
        install.check_assets(tmp_path, ("libero_object",))
    (tmp_path / "textures").rmdir()
    assert install.missing_assets(tmp_path, "libero_goal") == ["folder textures/"]


def test_installed_assets_complete_for_every_suite():
    from spread.benchmarks.libero import install

    assets = install.find_assets_dir()
    for suite in install.SUITES:
        assert install.missing_assets(assets, suite) == [], suite


# ----------------------------------------------------------------------------------- suites
def test_suites_tasks_orders_and_init_states(object_bench):
    from spread.benchmarks import get_benchmark

    assert object_bench.n_tasks == 10
    assert object_bench.tasks[0].language == "pick up the alphabet soup and place it in the basket"
    orders = object_bench.task_orders()
    assert len(orders) == 21 and orders[0] == list(range(10))
    assert all(sorted(order) == list(range(10)) for order in orders)
    assert object_bench.max_steps == 600 and object_bench.settle_steps == 5
    states = object_bench.init_states(3)
    assert states.shape[0] == 50 and states.dtype == np.float64 and np.all(np.isfinite(states))
    libero_90 = get_benchmark("libero_90")
    assert libero_90.n_tasks == 90 and libero_90.task_orders() == [list(range(90))]
    # LIBERO-90 names start with the scene; the language drops it
    assert libero_90.tasks[0].name.startswith("KITCHEN_SCENE") and "SCENE" not in libero_90.tasks[0].language
    clone = pickle.loads(pickle.dumps(object_bench))
    assert clone.tasks == object_bench.tasks
    with pytest.raises(IndexError):
        object_bench.init_states(10)


def test_unknown_names_and_arguments(object_bench):
    from spread.benchmarks.libero import make_benchmark

    with pytest.raises(ValueError, match="libero_100"):
        make_benchmark("libero_100")
    with pytest.raises(TypeError, match="colour"):
        object_bench.make_env(0, colour=True)


# ----------------------------------------------------------------------------------- envs
def _check_obs(obs, size):
    assert obs["agentview_rgb"].shape == (size, size, 3) and obs["agentview_rgb"].dtype == np.uint8
    assert obs["eye_in_hand_rgb"].shape == (size, size, 3) and obs["eye_in_hand_rgb"].dtype == np.uint8
    assert obs["joint_states"].shape == (7,) and obs["joint_states"].dtype == np.float32
    assert obs["gripper_states"].shape == (2,) and obs["gripper_states"].dtype == np.float32
    assert obs["ee_states"].shape == (6,)
    assert obs["agentview_rgb"].std() > 5  # a real picture, not a blank buffer


@pytest.mark.parametrize("suite", ["libero_goal", "libero_spatial"])
def test_env_of_each_suite_resets_and_steps(suite):
    from spread.benchmarks import get_benchmark

    bench = get_benchmark(suite)
    env = bench.make_env(0, image_size=IMAGE)
    try:
        obs, info = env.reset(options={"init_state": 2})
        _check_obs(obs, IMAGE)
        np.testing.assert_array_equal(env.get_state(), bench.init_states(0)[2])
        assert info["success"] is False and env.official
        obs, reward, terminated, truncated, info = env.step(np.zeros(7))
        _check_obs(obs, IMAGE)
        assert info["success"] is False and not terminated and not truncated
    finally:
        env.close()


def test_fixture_placement_follows_the_reset_seed():
    """Init states do not hold fixture poses (LIBERO re-samples the stove's at every reset):
    the same reset seed gives the same scene, also through a hard reset; another seed moves the
    stove within its region."""
    from spread.benchmarks import get_benchmark

    bench = get_benchmark("libero_goal")
    env = bench.make_env(7, cameras=False)
    hard = bench.make_env(7, cameras=False, fast_reset=False)
    try:
        stove = env.sim.model._model.body("flat_stove_1_main").id

        def scene(seed, which=env):
            which.reset(seed=seed, options={"init_state": 0})
            np.testing.assert_array_equal(which.get_state(), bench.init_states(7)[0])
            return which.sim.data._data.xpos.copy()

        first, again, other = scene(3), scene(3), scene(4)
        np.testing.assert_array_equal(first, again)
        np.testing.assert_array_equal(first, scene(3, hard))
        assert 1e-4 < np.abs(first[stove] - other[stove]).max() < 0.05
    finally:
        env.close()
        hard.close()


def test_object_env_contract_and_bad_input(object_env, object_bench):
    obs, info = object_env.reset(options={"init_state": 0})
    _check_obs(obs, OBJECT_IMAGE)
    assert object_env.observation_space.contains(obs)
    np.testing.assert_array_equal(object_env.get_state(), object_bench.init_states(0)[0])
    for bad in (np.zeros(6), np.full(7, np.nan)):
        with pytest.raises(ValueError, match="action"):
            object_env.step(bad)
    with pytest.raises(ValueError, match="init_state"):
        object_env.reset(options={"init_state": 50})
    with pytest.raises(ValueError, match="state has shape"):
        object_env.reset(options={"state": np.zeros(3)})


def test_success_predicate_follows_the_goal(object_env):
    """Teleport the soup into the basket: LIBERO's goal predicate (and info) turns true."""
    object_env.reset(options={"init_state": 0})
    robosuite_env = object_env.robosuite_env
    assert not object_env.check_success()
    region = robosuite_env.object_states_dict["basket_1_contain_region"].get_geom_state()["pos"]
    joint = robosuite_env.get_object("alphabet_soup_1").joints[-1]
    qpos = object_env.sim.data.get_joint_qpos(joint).copy()
    qpos[:3] = region + [0.0, 0.0, 0.02]
    object_env.sim.data.set_joint_qpos(joint, qpos)
    object_env.sim.forward()
    assert object_env.check_success()
    *_, terminated, _, info = object_env.step(np.zeros(7))
    assert info["success"] and terminated


def test_fast_reset_matches_hard_reset(object_env):
    first, _ = object_env.reset(options={"init_state": 4})
    for _ in range(3):
        object_env.step(np.array([0.5, 0, 0, 0, 0, 0, 1.0]))
    fast, _ = object_env.reset(options={"init_state": 4})
    object_env.fast_reset = False
    try:
        hard, _ = object_env.reset(options={"init_state": 4})
    finally:
        object_env.fast_reset = True
    for key in first:
        np.testing.assert_array_equal(fast[key], first[key], err_msg=key)
        np.testing.assert_array_equal(fast[key], hard[key], err_msg=key)
    # and the dynamics from there agree (LIBERO's settle steps)
    a = [object_env.step(np.zeros(7))[0] for _ in range(2)][-1]
    object_env.reset(options={"init_state": 4})
    b = [object_env.step(np.zeros(7))[0] for _ in range(2)][-1]
    np.testing.assert_allclose(a["joint_states"], b["joint_states"], atol=1e-6)


def _project_natural(sim, camera: str, point: np.ndarray, size: int) -> tuple[float, float]:
    """Row (from the top of an upright picture) and column of a world point, pinhole model."""
    cam = sim.model.camera_name2id(camera)
    position = sim.data.cam_xpos[cam]
    rotation = sim.data.cam_xmat[cam].reshape(3, 3)
    x, y, z = rotation.T @ (np.asarray(point, dtype=np.float64) - position)  # MuJoCo: looks along -z, y up
    focal = (size / 2) / np.tan(np.deg2rad(sim.model.cam_fovy[cam]) / 2)
    return size / 2 - focal * y / -z, size / 2 + focal * x / -z


def _segmentation(sim, camera: str, size: int) -> np.ndarray:
    """Geom id per pixel of MuJoCo's raw offscreen buffer (robosuite's own decoder overflows uint8
    under numpy 2)."""
    import mujoco

    context = sim._render_context_offscreen
    context.render(size, size, camera_id=sim.model.camera_name2id(camera), segmentation=True)
    rgb = np.empty((size, size, 3), dtype=np.uint8)
    mujoco.mjr_readPixels(rgb=rgb, depth=None, viewport=mujoco.MjrRect(0, 0, size, size), con=context.con)
    segment = rgb.astype(np.int64) @ np.array([1, 1 << 8, 1 << 16])
    geom_of_segment = np.full(context.scn.ngeom + 1, -1)
    for i in range(context.scn.ngeom):
        geom = context.scn.geoms[i]
        if geom.segid != -1 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
            geom_of_segment[geom.segid + 1] = geom.objid
    segment[segment > context.scn.ngeom] = 0
    return geom_of_segment[segment]


def test_images_are_flipped_as_rendered_and_as_official_data(object_env, object_bench):
    """Images are MuJoCo's raw buffer (row 0 = bottom of the view), as LIBERO's datasets store them."""
    assert object_bench.image_convention == "flipped"
    _check_flipped(object_env, OBJECT_IMAGE)


def _check_flipped(object_env, size: int) -> None:
    obs, _ = object_env.reset(options={"init_state": 0})
    raw = object_env.sim.render(camera_name="agentview", width=size, height=size)
    np.testing.assert_array_equal(obs["agentview_rgb"], raw)
    # where objects are in the picture: segmentation (the same raw buffer) vs a pinhole projection
    sim, robosuite_env = object_env.sim, object_env.robosuite_env
    seg = _segmentation(sim, "agentview", size)
    body_root = sim.model._model.body_rootid
    checked = 0
    for name in robosuite_env.objects_dict:
        root = robosuite_env.obj_body_id[name]
        geoms = [g for g in range(sim.model.ngeom) if body_root[sim.model.geom_bodyid[g]] == root]
        rows, cols = np.nonzero(np.isin(seg, geoms))
        natural_row, col = _project_natural(sim, "agentview", sim.data.body_xpos[root], size)
        if len(rows) < 4 or abs(natural_row - (size - 1) / 2) < 10:
            continue  # hidden, or too near the middle row to tell the conventions apart
        assert abs(cols.mean() - col) < 5, name
        assert abs(rows.mean() - (size - 1 - natural_row)) < 5, name  # flipped
        assert abs(rows.mean() - natural_row) > 10, name  # and not upright
        checked += 1
    assert checked >= 1


def test_fast_render_is_marked_unofficial_and_envs_share_a_process(object_bench, object_env):
    before, _ = object_env.reset(options={"init_state": 0})
    env = object_bench.make_env(0, image_size=OBJECT_IMAGE, fast_render=True)
    try:
        obs, info = env.reset(options={"init_state": 0})
        assert env.official is False and info["official"] is False
        _check_obs(obs, OBJECT_IMAGE)
        assert env.step(np.zeros(7))[-1]["official"] is False
        assert np.abs(obs["agentview_rgb"].astype(int) - before["agentview_rgb"]).mean() < 20  # same scene
    finally:
        env.close()
    # robosuite renders into whatever GL context is current: ours must still draw its own pictures
    after, _ = object_env.reset(options={"init_state": 0})
    np.testing.assert_array_equal(after["agentview_rgb"], before["agentview_rgb"])


# ----------------------------------------------------------------------------------- expert + data
def test_expert_solves_a_task_and_demo_round_trips(object_env, object_bench, tmp_path):
    from spread.data.hdf5 import DemoFileError, DemoWriter, read_task_demos

    expert = object_bench.expert(0)
    obs, _ = object_env.reset(options={"init_state": 0})
    for _ in range(object_bench.settle_steps):
        obs, *_ = object_env.step(np.zeros(7))
    expert.reset(object_env, np.random.default_rng(0))
    steps = {"actions": [], "states": [], "obs": {key: [] for key in obs}}
    success = False
    for _ in range(400):
        action = expert.act(obs, object_env)
        steps["states"].append(object_env.get_state())
        for key, value in obs.items():
            steps["obs"][key].append(value)
        steps["actions"].append(action)
        obs, _, terminated, _, info = object_env.step(action)
        if info["success"]:
            success = True
            break
    assert success, "scripted expert failed on libero_object task 0, init state 0"
    task = object_bench.task(0)
    path = tmp_path / f"{task.name}_demo.hdf5"
    writer = DemoWriter(
        path,
        benchmark=object_bench.name,
        task_name=task.name,
        language=task.language,
        image_convention=object_bench.image_convention,
        scripted=True,
    )
    writer.append(
        np.array(steps["actions"]),
        {k: np.array(v) for k, v in steps["obs"].items()},
        states=np.array(steps["states"]),
    )
    writer.finalize()
    demos = read_task_demos(path)
    assert demos.n_demos == 1 and demos.language == task.language
    assert demos.image_convention == "flipped"
    np.testing.assert_array_equal(demos.obs["agentview_rgb"][0], np.array(steps["obs"]["agentview_rgb"]))
    np.testing.assert_allclose(demos.actions[0], np.array(steps["actions"]), atol=1e-6)
    # replaying the recorded first state reproduces the first state and (up to the few pixels that
    # robosuite's sub-step image sampling moves) the first picture
    replay, _ = object_env.reset(options={"state": demos.states[0][0]})
    np.testing.assert_array_equal(object_env.get_state(), demos.states[0][0])
    first = demos.obs["agentview_rgb"][0][0].astype(np.float64)
    assert np.abs(replay["agentview_rgb"] - first).mean() < 2.0
    # a truncated copy is refused with the file named
    broken = tmp_path / "broken_demo.hdf5"
    broken.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DemoFileError, match="broken_demo"):
        read_task_demos(broken)


@pytest.mark.parametrize(
    "task, max_steps",
    [(0, 300), (7, 300), (5, 600), (3, 600)],  # 600: LIBERO's budget (a jittered push takes 140-315)
    ids=["open_drawer", "turn_on_stove", "push_plate", "set_aside_open_and_place"],
)
def test_goal_experts(task, max_steps):
    """LIBERO-GOAL's goals beyond pick and place: open the middle drawer (a slide), turn on the
    stove (a knob), push the plate in front of the stove, and put the bowl in the top drawer,
    which starts closed with the bowl in its way (three experts in a chain)."""
    from spread.benchmarks import get_benchmark
    from spread.benchmarks.libero.expert_rates import run_episode

    bench = get_benchmark("libero_goal")
    env = bench.make_env(task, cameras=False)
    try:
        expert = bench.expert(task)
        success, steps = run_episode(env, expert, 0, bench.settle_steps, max_steps)
        assert success, f"scripted expert failed on libero_goal task {task}, init state 0"
        if task == 3:
            assert expert.index == 2 and expert.experts[0].aside is not None  # the bowl was moved
        else:
            assert expert.phase == ("push" if task == 5 else "move")
    finally:
        env.close()


def test_unsupported_goals_are_named():
    from spread.benchmarks import get_benchmark
    from spread.benchmarks.libero.experts import UnsupportedTask, make_expert, parse_goal

    libero_10 = get_benchmark("libero_10")
    multi = next(k for k in range(libero_10.n_tasks) if len(parse_goal(libero_10.bddl_file(k))) > 1)
    with pytest.raises(UnsupportedTask, match="single-predicate"):
        make_expert(libero_10.bddl_file(multi))


def test_demo_init_states_start_the_robot_as_the_official_states_do(object_bench, object_env):
    """The arm at its initial joints plus noise of the official states' size (a soft reset alone
    left it without noise, a start no evaluation episode has), the gripper and all velocities as
    in the official states."""
    states, official = object_bench.demo_init_states(0, 16), object_bench.init_states(0)
    robot, nq = object_env.libero.env.robots[0], object_env.sim.model.nq
    arm = 1 + np.asarray(robot._ref_joint_pos_indexes)  # flat state: time, qpos, qvel
    fingers = 1 + np.asarray(robot._ref_gripper_joint_pos_indexes)
    velocities = 1 + nq + np.r_[robot._ref_joint_vel_indexes, robot._ref_gripper_joint_vel_indexes]
    for starts in (official, states):  # the official states are what the demo starts must match
        assert 0.01 < starts[:, arm].std(axis=0).mean() < 0.03
        assert np.abs(starts[:, arm].mean(axis=0) - robot.init_qpos).max() < 0.02
    np.testing.assert_allclose(states[:, fingers], official[:16, fingers], atol=1e-6)
    np.testing.assert_allclose(official[:, velocities], 0.0, atol=1e-8)
    np.testing.assert_allclose(states[:, velocities], 0.0, atol=1e-8)


def test_demo_init_states_are_apart_from_official(object_bench, object_env):
    states = object_bench.demo_init_states(0, 2)
    official = object_bench.init_states(0)
    assert states.shape == (2, official.shape[1])
    assert np.abs(states[:, None] - official[None]).max(axis=-1).min() > 1e-3
    assert np.abs(states[0] - states[1]).max() > 1e-3
    # the demos driver's call: the same stream, reproducibly
    object_env.reset(options={"init_state": 1, "split": "demo"})
    np.testing.assert_array_equal(object_env.get_state(), states[1])
    with pytest.raises(ValueError, match="split"):
        object_env.reset(options={"init_state": 0, "split": "train"})
    with pytest.raises(ValueError, match="unknown reset options"):
        object_env.reset(options={"init_sate": 0})


def test_expert_commands_carry_hand_jitter_drawn_from_the_episode_generator(object_bench, object_env):
    """Every motion command varies (rotation too: without jitter it barely moved, std ~0.005, and
    the GMM's near-zero scales there swamped BC's gradients), and the episode's generator fixes
    the jitter, so a recorded demo reruns exactly."""

    def commands(seed: int, steps: int = 40) -> np.ndarray:
        expert = object_bench.expert(0)
        obs, _ = object_env.reset(seed=0, options={"init_state": 0})
        expert.reset(object_env, np.random.default_rng(seed))
        actions = []
        for _ in range(steps):
            actions.append(expert.act(obs, object_env))
            obs, *_ = object_env.step(actions[-1])
        return np.array(actions)

    # (other first: an env's first episode after it is built differs from later ones by ~1e-4,
    # likely the solver's warm start, which the flat state does not hold)
    other, first, again = commands(2), commands(1), commands(1)
    np.testing.assert_array_equal(first, again)
    assert np.abs(first - other)[:, :6].min(axis=0).max() > 0  # another generator, other commands
    assert (first[:, 3:6].std(axis=0) > 0.02).all(), first[:, 3:6].std(axis=0)
    assert set(np.unique(first[:, 6])) <= {-1.0, 1.0}  # the gripper command stays binary
