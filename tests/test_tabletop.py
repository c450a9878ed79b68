"""The embedded tabletop benchmark: suites, envs, init states, predicates, experts, errors."""

from __future__ import annotations

import multiprocessing as mp
import pickle

import numpy as np
import pytest

from spread.benchmarks import get_benchmark
from spread.benchmarks.tabletop import N_EVAL_INIT_STATES, TabletopBenchmark
from spread.benchmarks.tabletop.measure import expert_success, run_expert_episode
from spread.benchmarks.tabletop.scene import BASKET_FLOOR, FINGER_OPEN
from spread.benchmarks.tabletop.tasks import SUITES

SUITE_NAMES = list(SUITES)
SMALL = 32  # image size for tests that do not look at pictures


@pytest.fixture(scope="module")
def benches():
    return {name: get_benchmark(name) for name in SUITE_NAMES}


@pytest.fixture
def goal_env(benches):
    envs = []

    def make(k, image_size=SMALL):
        env = benches["tabletop_goal"].make_env(k, image_size=image_size)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


# ------------------------------------------------------------------ suites and tasks
@pytest.mark.parametrize("name", SUITE_NAMES)
def test_suite_has_ten_distinct_tasks(benches, name):
    bench = benches[name]
    assert bench.name == name and bench.n_tasks == 10
    assert [t.index for t in bench.tasks] == list(range(10))
    assert len({t.language for t in bench.tasks}) == 10
    assert len({t.name for t in bench.tasks}) == 10
    assert bench.image_convention == "upright"
    assert 80 <= bench.max_steps <= 600 and bench.settle_steps == 0
    assert bench.task_orders() == [list(range(10))]


def test_unknown_names_and_indices_raise(benches):
    with pytest.raises(ValueError, match="unknown benchmark"):
        get_benchmark("tabletop_nope")
    with pytest.raises(ValueError, match="unknown tabletop suite"):
        TabletopBenchmark("libero_object")
    bench = benches["tabletop_object"]
    for call in (bench.make_env, bench.init_states, bench.expert):
        with pytest.raises(IndexError, match="has 10 tasks"):
            call(10)
    with pytest.raises(ValueError, match="unknown split"):
        bench.init_states(0, split="train")
    with pytest.raises(ValueError, match="non-negative"):
        bench.demo_init_state(0, -1)
    with pytest.raises(TypeError, match="no options"):
        get_benchmark("tabletop_goal", foo=1)


# ------------------------------------------------------------------ init states
@pytest.mark.parametrize("name", SUITE_NAMES)
def test_init_states_fixed_reproducible_and_disjoint_from_demos(benches, name):
    bench = benches[name]
    k = 3
    states = bench.init_states(k)
    env = bench.make_env(k, image_size=SMALL)
    assert states.shape == (N_EVAL_INIT_STATES, env.state_dim) and states.dtype == np.float64
    env.close()
    fresh = TabletopBenchmark(name)  # recomputed from the package alone, no cache
    np.testing.assert_array_equal(fresh.init_states(k), states)
    assert len(np.unique(states.round(9), axis=0)) == N_EVAL_INIT_STATES  # all different
    demos = np.stack([fresh.demo_init_state(k, i) for i in range(N_EVAL_INIT_STATES)])
    val = fresh.init_states(k, split="val")
    np.testing.assert_array_equal(fresh.demo_init_state(k, 7), demos[7])
    for other in (demos, val):
        dist = np.abs(states[:, None, :] - other[None, :, :]).max(-1)
        assert dist.min() > 1e-3  # no demo or validation start equals an evaluation start


def test_reset_to_init_state_is_reproducible(benches):
    bench = benches["tabletop_spatial"]
    env = bench.make_env(2, image_size=SMALL)
    obs1, info = env.reset(options={"init_state": 4})
    s1 = env.get_state()
    env.step(np.array([1, 0, 0, 0, 0, 0, 1.0]))
    obs2, _ = env.reset(options={"init_state": 4})
    np.testing.assert_array_equal(env.get_state(), s1)
    np.testing.assert_array_equal(s1, bench.init_states(2)[4])
    np.testing.assert_array_equal(obs1["agentview_rgb"], obs2["agentview_rgb"])
    assert info["success"] is False
    # a demo-split start and a raw state are accepted too
    env.reset(options={"init_state": 3, "split": "demo"})
    np.testing.assert_array_equal(env.get_state(), bench.demo_init_state(2, 3))
    env.reset(options={"state": s1})
    np.testing.assert_array_equal(env.get_state(), s1)
    env.close()


def test_reset_without_pin_is_seeded(benches):
    env = benches["tabletop_object"].make_env(1, image_size=SMALL)
    env.reset(seed=5)
    a = env.get_state()
    env.reset(seed=5)
    np.testing.assert_array_equal(env.get_state(), a)
    others = []
    for seed in (6, 7, 8):  # and the seed decides it: an env that ignored it would pass the above
        env.reset(seed=seed)
        others.append(env.get_state())
    assert all(not np.array_equal(state, a) for state in others)
    env.close()


# ------------------------------------------------------------------ observations and actions
@pytest.mark.parametrize("size", [128, 64])
def test_observation_shapes_and_dtypes(benches, size):
    env = benches["tabletop_object"].make_env(0, image_size=size)
    obs, _ = env.reset(options={"init_state": 0})
    for cam in ("agentview_rgb", "eye_in_hand_rgb"):
        assert obs[cam].shape == (size, size, 3) and obs[cam].dtype == np.uint8
        assert obs[cam].std() > 5  # a real picture, not a blank buffer
    assert obs["joint_states"].shape == (4,) and obs["joint_states"].dtype == np.float32
    assert obs["gripper_states"].shape == (2,) and obs["gripper_states"].dtype == np.float32
    assert obs["ee_pos"].shape == (3,)
    assert env.observation_space.contains(obs)
    assert env.get_state().dtype == np.float64
    env.close()


def test_images_are_upright(benches):
    """Row 0 is the top: agentview shows the dark backdrop above the light table."""
    env = benches["tabletop_object"].make_env(0, image_size=64)
    obs, _ = env.reset(options={"init_state": 0})
    img = obs["agentview_rgb"].astype(float)
    assert img[:4].mean() + 40 < img[-8:].mean()
    env.close()


def test_actions_move_joints_and_close_gripper(benches):
    env = benches["tabletop_goal"].make_env(0, image_size=SMALL)
    obs0, _ = env.reset(options={"init_state": 0})
    obs = obs0
    for _ in range(5):
        obs, *_ = env.step(np.array([1.0, 0, -1.0, 0, 0, 1.0, -1.0]))
    # joint_states are the joints scaled from their limits to [-1, 1]: back to metres / radians
    half_range = (env._arm_range[:, 1] - env._arm_range[:, 0]) / 2
    dq = (obs["joint_states"] - obs0["joint_states"]) * half_range
    assert dq[0] > 0.05 and dq[2] < -0.05 and dq[3] > 0.3  # x right, z down, yaw turned
    assert abs(dq[1]) < 0.01  # y untouched
    np.testing.assert_allclose(obs["joint_states"], env.normalized_joints(), atol=1e-6)
    assert np.all(np.abs(obs["joint_states"]) <= 1.0)
    np.testing.assert_allclose(obs["gripper_states"], 1.0, atol=2e-3 / FINGER_OPEN)  # fully open
    for _ in range(10):  # 8 steps from open to closed, then the fingers settle
        obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert np.all(obs["gripper_states"] < 0.003 / FINGER_OPEN)  # closed on nothing
    env.close()


def test_gripper_integrates_the_sign_of_its_command(benches):
    """robosuite's Panda gripper: only the sign counts, 0.25 of the range per step, 0 holds."""
    env = benches["tabletop_object"].make_env(0, image_size=SMALL)

    def closure():  # the finger set-point, -1 open .. +1 closed
        return 1.0 - 2.0 * env.data.ctrl[4] / FINGER_OPEN

    def closure_after(commands):
        env.reset(options={"init_state": 0})
        for g in commands:
            env.step(np.array([0, 0, 0, 0, 0, 0, g]))
        return closure()

    assert closure_after([]) == pytest.approx(-1.0)
    assert closure_after([1.0] * 2) == pytest.approx(-0.5)
    assert closure_after([0.05] * 2) == pytest.approx(-0.5)  # the magnitude is ignored
    assert closure_after([1.0] * 2 + [0.0] * 3) == pytest.approx(-0.5)  # 0 holds
    assert closure_after([1.0] * 12) == pytest.approx(1.0)  # saturates
    # a one-step flicker to "open" while closed moves the set-point by an eighth of the travel
    assert closure_after([1.0] * 12 + [-1.0]) == pytest.approx(0.75)
    state = env.get_state()  # the set-point is in ctrl, so a saved state restores it
    env.reset(options={"state": state})
    assert closure() == pytest.approx(0.75)
    env.close()


def test_bad_actions_and_options_raise(benches):
    env = benches["tabletop_object"].make_env(0, image_size=SMALL)
    env.reset(options={"init_state": 0})
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(IndexError, match="out of range"):
        env.reset(options={"init_state": N_EVAL_INIT_STATES})
    with pytest.raises(IndexError, match="out of range"):
        env.reset(options={"init_state": -1})
    with pytest.raises(TypeError, match="integer index"):
        env.reset(options={"init_state": 1.5})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"init": 0})
    with pytest.raises(ValueError, match="unknown split"):
        env.reset(options={"init_state": 0, "split": "test"})
    with pytest.raises(ValueError, match="state must have shape"):
        env.set_state(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.set_state(np.full(env.state_dim, np.nan))
    with pytest.raises(ValueError, match="image_size"):
        benches["tabletop_object"].make_env(0, image_size=0)
    env.close()


# ------------------------------------------------------------------ goal predicates
def _rest(env, name, xyz, yaw=0.0):
    env.set_body_pose(name, xyz, yaw)


@pytest.mark.parametrize("k", range(10))
def test_goal_predicates_false_initially(benches, k):
    env = benches["tabletop_goal"].make_env(k, image_size=SMALL)
    for i in (0, 17, 49):
        env.reset(options={"init_state": i})
        assert not env.success()
    env.close()


def test_goal_predicates_true_on_constructed_states(goal_env):
    env = goal_env(0)  # red cube in the basket
    env.reset(options={"init_state": 0})
    basket, _ = env.body_pose("basket")
    _rest(env, "red_cube", basket + [0.01, -0.02, BASKET_FLOOR + 0.022])
    assert env.success()
    _rest(env, "red_cube", basket + [0.1, 0.0, 0.022])  # beside it
    assert not env.success()

    env = goal_env(1)  # red cube on the plate
    env.reset(options={"init_state": 0})
    plate, _ = env.body_pose("plate")
    _rest(env, "red_cube", plate + [0.02, 0.0, 0.012 + 0.022])
    assert env.success()
    _rest(env, "red_cube", plate + [0.02, 0.0, 0.012 + 0.022 + 0.05])  # hovering above
    assert not env.success()

    env = goal_env(5)  # red cube stacked on the blue cube
    env.reset(options={"init_state": 0})
    blue, _ = env.body_pose("blue_cube")
    _rest(env, "red_cube", blue + [0.005, 0.0, 0.044])
    assert env.success()

    env = goal_env(7)  # red cube pushed onto the yellow square
    env.reset(options={"init_state": 0})
    zone = env.task.scene.fixed_positions["zone"]
    _rest(env, "red_cube", [zone[0] + 0.02, zone[1], 0.022])
    assert env.success()

    env = goal_env(9)  # button pressed
    env.reset(options={"init_state": 0})
    adr = env.model.joint("button_joint").qposadr[0]
    env.data.qpos[adr] = -0.012
    assert env.success()


def test_object_held_by_the_fingers_does_not_count(goal_env):
    env = goal_env(0)
    env.reset(options={"init_state": 0})
    basket, _ = env.body_pose("basket")
    target = basket + [0.0, 0.0, BASKET_FLOOR + 0.022]
    _rest(env, "red_cube", target)
    # bring the open fingers around the cube, then squeeze
    q = env.data.qpos[env._arm_qadr].copy()
    env.data.qpos[env._arm_qadr[:3]] = q[:3] + (target - env.ee_pos) + [0, 0, 0.01]
    env.data.ctrl[:3] = env.data.qpos[env._arm_qadr[:3]]
    env.data.qpos[env._arm_qadr[3]] = env.data.ctrl[3] = 0.0
    for _ in range(6):
        env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert env.touching_fingers("red_cube") == 2
    assert not env.success()


# ------------------------------------------------------------------ experts
@pytest.mark.parametrize("name,k", [("tabletop_object", 0), ("tabletop_spatial", 4), ("tabletop_goal", 7)])
def test_one_expert_episode_succeeds(benches, name, k):
    bench = benches[name]
    env = bench.make_env(k, image_size=SMALL)
    expert = bench.expert(k)
    ok, steps = run_expert_episode(env, expert, init_state=0, seed=0, max_steps=bench.max_steps)
    env.close()
    assert ok and steps < 200


def test_expert_actions_vary_in_every_dimension(benches):
    """No action dimension of a demo is constant: a constant one collapses the GMM scale (see expert.py)."""
    bench = benches["tabletop_object"]
    env = bench.make_env(0, image_size=SMALL)
    expert = bench.expert(0)
    obs, _ = env.reset(options={"init_state": 0, "split": "demo"})
    expert.reset(env, np.random.default_rng(0))
    actions = []
    for _ in range(40):
        action = expert.act(obs, env)
        actions.append(action)
        obs, *_ = env.step(action)
    env.close()
    assert np.all(np.std(actions, axis=0) > 1e-3), np.std(actions, axis=0)


def test_grasp_lifts_the_object_through_contacts(benches):
    """The expert's lift raises the cube only while both finger pads touch it (no welding)."""
    bench = benches["tabletop_object"]
    env = bench.make_env(0, image_size=SMALL)
    expert = bench.expert(0)
    obs, _ = env.reset(options={"init_state": 1})
    expert.reset(env, np.random.default_rng(1))
    lifted_while_held = False
    for _ in range(bench.max_steps):
        obs, _, done, _, _ = env.step(expert.act(obs, env))
        z = env.body_pose("red_cube")[0][2]
        if z > 0.08:
            assert env.touching_fingers("red_cube") == 2
            lifted_while_held = True
        if done:
            break
    assert lifted_while_held
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", SUITE_NAMES)
@pytest.mark.parametrize("k", range(10))
def test_expert_solves_95_percent_of_eval_init_states(benches, name, k):
    result = expert_success(benches[name], k, n=N_EVAL_INIT_STATES)
    assert result["success"] >= 0.95, result


# ------------------------------------------------------------------ pickling and workers
def _worker(payload):
    bench, k = pickle.loads(payload)
    env = bench.make_env(k, image_size=SMALL)
    obs, _ = env.reset(options={"init_state": 2})
    state = env.get_state()
    env.close()
    return obs["agentview_rgb"].shape, state


def test_benchmark_and_env_pickle_and_run_in_a_spawned_worker(benches):
    bench = benches["tabletop_goal"]
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        shape, state = pool.apply(_worker, (pickle.dumps((bench, 3)),))
    assert shape == (SMALL, SMALL, 3)
    np.testing.assert_array_equal(state, bench.init_states(3)[2])

    env = bench.make_env(3, image_size=SMALL)
    env.reset(options={"init_state": 5})
    env.step(np.array([0.5, 0.2, 0, 0, 0, 0, 1.0]))
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(clone.get_state(), env.get_state())
    a = env.step(np.zeros(7))[0]["joint_states"]
    b = clone.step(np.zeros(7))[0]["joint_states"]
    np.testing.assert_allclose(a, b, atol=1e-9)
    env.close()
    clone.close()
    env.close()  # closing twice is harmless


def test_expert_recovers_when_the_object_is_dropped(benches):
    """Knock the cube out of the hand mid-transport: the expert goes back and re-grasps it."""
    bench = benches["tabletop_object"]
    env = bench.make_env(2, image_size=SMALL)
    expert = bench.expert(2)
    obs, _ = env.reset(options={"init_state": 3})
    expert.reset(env, np.random.default_rng(3))
    dropped = False
    for _ in range(bench.max_steps):
        obs, _, done, _, _ = env.step(expert.act(obs, env))
        if expert.phase == "transport" and not dropped:
            env.set_body_pose("blue_cube", [-0.15, -0.1, 0.022])  # back on the table, away from the hand
            dropped = True
        if done:
            break
    assert dropped and expert.retries >= 1 and env.success()
    env.close()


def test_expert_demos_vary_with_the_seed(benches):
    bench = benches["tabletop_goal"]
    env = bench.make_env(1, image_size=SMALL)
    expert = bench.expert(1)
    runs = []
    for seed in (0, 1):
        obs, _ = env.reset(options={"init_state": 0})
        expert.reset(env, np.random.default_rng(seed))
        path = []
        for _ in range(20):
            obs, *_ = env.step(expert.act(obs, env))
            path.append(obs["ee_pos"])
        runs.append(np.stack(path))
    assert np.abs(runs[0] - runs[1]).max() > 0.005
    env.close()


def test_env_passes_gymnasium_checker(benches):
    from gymnasium.utils.env_checker import check_env

    env = benches["tabletop_spatial"].make_env(0, image_size=SMALL)
    with pytest.warns(UserWarning):  # only the infinite bounds of the proprioception boxes
        check_env(env, skip_render_check=True)
    env.close()


def test_several_envs_in_one_process_render_their_own_scenes(benches):
    bench = benches["tabletop_object"]
    e1, e2 = bench.make_env(0, image_size=SMALL), bench.make_env(1, image_size=SMALL)
    first1, _ = e1.reset(options={"init_state": 0})
    first2, _ = e2.reset(options={"init_state": 0})
    again1, again2 = e1.render_cameras()[0], e2.render_cameras()[0]  # interleaved GL contexts
    np.testing.assert_array_equal(first1["agentview_rgb"], again1)
    np.testing.assert_array_equal(first2["agentview_rgb"], again2)
    assert not np.array_equal(again1, again2)
    e1.close()
    e2.close()
