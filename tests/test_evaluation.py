"""Vectorized evaluation: success counting, one batched call per step, early finish, worker errors,
in-process vs sub-process agreement, the policy adapter. Uses a tiny test-double benchmark
(``ToyBench``, also used by tests/test_demos.py) and, when present, the tabletop benchmark."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest

from spread.benchmarks.base import Benchmark, TaskSpec
from spread.evaluation import EnvPool, EvaluationError, evaluate, save_video

# torch is imported inside the PolicyRunner tests only: worker processes import this module to
# unpickle ToyBench, and importing torch there would make every worker start seconds slower.


class ToyEnv(gym.Env):
    """A point on a line that must reach a target; images encode the position.

    Init state i: start at 0, target at ``0.1 * (i + 1)`` (eval) or ``0.05 * (i % 7 + 1)`` (demo).
    An action moves the point by ``0.05 * action[0]``; success within 0.01 of the target.
    ``fail_init`` raises in reset, ``crash_init`` kills the worker process in step.
    """

    def __init__(self, task_index, image_size, fail_init=None, crash_init=None, max_episode_steps=None):
        self.task_index, self.image_size = task_index, image_size
        self.fail_init, self.crash_init = fail_init, crash_init
        self.max_episode_steps = max_episode_steps
        self.x, self.target, self.init_id, self.t, self.jitter = 0.0, 0.0, None, 0, 0.0

    def _obs(self):
        level = np.uint8(min(255, int(self.x * 100)))
        image = np.full((self.image_size, self.image_size, 3), level, dtype=np.uint8)
        return {
            "agentview_rgb": image,
            "eye_in_hand_rgb": 255 - image,
            "joint_states": np.array([self.x, self.target, 0.0], dtype=np.float32),
            "gripper_states": np.array([self.t, self.jitter], dtype=np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        i = options["init_state"]
        if i == self.fail_init:
            raise RuntimeError("simulated reset failure")
        split = options.get("split", "eval")
        self.target = 0.1 * (i + 1) if split == "eval" else 0.05 * (i % 7 + 1)
        self.x, self.init_id, self.t = 0.0, i, 0
        self.jitter = float(self.np_random.uniform(0, 1e-3))  # seeded: reveals the episode seed
        return self._obs(), {}

    def step(self, action):
        action = np.asarray(action)
        assert action.shape == (7,)
        if self.init_id == self.crash_init and self.t == 2:
            os._exit(3)
        self.x += 0.05 * float(np.clip(action[0], -1, 1))
        self.t += 1
        success = abs(self.x - self.target) < 0.01
        truncated = self.max_episode_steps is not None and self.t >= self.max_episode_steps
        return self._obs(), float(success), success, truncated, {"success": success}

    def get_state(self):
        return np.array([self.x, self.target, self.t], dtype=np.float64)


class ToyExpert:
    def __init__(self, fail_every=0):
        self.fail_every = fail_every

    def reset(self, env, rng):
        self.noise = rng.normal(0, 0.01)
        self.give_up = self.fail_every and env.unwrapped.init_id % self.fail_every == 0

    def act(self, obs, env):
        action = np.zeros(7, dtype=np.float32)
        if not self.give_up:
            action[0] = np.clip(20 * (env.unwrapped.target - env.unwrapped.x), -1, 1) + self.noise
        return action


class ToyBench(Benchmark):
    name = "toy"
    max_steps = 40
    settle_steps = 2

    def __init__(self, n_tasks=2, n_init=6, expert_fail_every=0, **env_kwargs):
        self.tasks = [TaskSpec(k, f"reach_{k}", f"reach target {k}") for k in range(n_tasks)]
        self.n_init, self.expert_fail_every, self.env_kwargs = n_init, expert_fail_every, env_kwargs

    def make_env(self, k, image_size=128, **kwargs):
        self.task(k)
        return ToyEnv(k, image_size, **{**self.env_kwargs, **kwargs})

    def init_states(self, k):
        return np.arange(self.n_init, dtype=np.float64)[:, None]

    def expert(self, k):
        return ToyExpert(self.expert_fail_every)


def go_right(obs_batch):
    """Deterministic: full speed towards the target, zero when there."""
    actions = np.zeros((len(obs_batch["joint_states"]), 7), dtype=np.float32)
    x, target = obs_batch["joint_states"][:, 0], obs_batch["joint_states"][:, 1]
    actions[:, 0] = np.clip(20 * (target - x), -1, 1)
    return actions


class CountingPolicy:
    def __init__(self, inner=go_right):
        self.inner, self.calls, self.batch_sizes, self.resets = inner, 0, [], 0

    def reset(self):
        self.resets += 1

    def __call__(self, obs_batch):
        self.calls += 1
        self.batch_sizes.append(len(obs_batch["episode"]))
        return self.inner(obs_batch)


@pytest.fixture(scope="module")
def pool():
    pool = EnvPool()
    yield pool
    pool.close()


def test_in_process_success_and_lengths():
    bench = ToyBench()
    result = evaluate(go_right, bench, 0, init_state_ids=[0, 1, 2, 5], max_steps=9)
    # target 0.1*(i+1) at 0.05 per step: needs 2, 4, 6, 12 steps; 12 > max_steps fails
    assert result.successes == [True, True, True, False]
    assert result.lengths == [2, 4, 6, 9]
    assert result.success_rate == pytest.approx(0.75)
    assert result.steps == 2 + 4 + 6 + 9  # sequential: one call per step of each episode


def test_default_protocol_takes_benchmark_settings():
    bench = ToyBench(n_init=30)
    policy = CountingPolicy()
    result = evaluate(policy, bench, 1)
    assert result.init_state_ids == list(range(20))  # LIBERO: 20 episodes
    assert max(result.lengths) == bench.max_steps  # far targets hit the horizon
    assert policy.resets == 1


def test_one_batched_call_per_step_and_early_finish(pool):
    bench = ToyBench()
    policy = CountingPolicy()
    result = evaluate(policy, bench, 0, init_state_ids=[0, 1, 3], n_workers=3, max_steps=20, pool=pool)
    assert result.successes == [True, True, True]
    assert result.lengths == [2, 4, 8]
    # lockstep: as many calls as the longest episode; finished envs leave the batch
    assert policy.calls == result.steps == 8
    assert policy.batch_sizes == [3, 3, 2, 2, 1, 1, 1, 1]


def test_more_episodes_than_workers_refill_free_slots(pool):
    bench = ToyBench(n_init=6)
    policy = CountingPolicy()
    result = evaluate(policy, bench, 0, init_state_ids=range(6), n_workers=2, max_steps=30, pool=pool)
    assert result.successes == [True] * 6
    assert result.lengths == [2, 4, 6, 8, 10, 12]
    assert max(policy.batch_sizes) == 2
    assert sum(policy.batch_sizes) == sum(result.lengths)


def test_in_process_and_subprocess_agree(pool):
    bench = ToyBench()

    def noisy_but_deterministic(obs_batch):
        actions = go_right(obs_batch)
        # depends on the observation only, so batching cannot change an episode
        actions[:, 0] *= 0.3 + (obs_batch["joint_states"][:, 1] * 7) % 1.0
        return actions

    ids = [0, 1, 2, 3, 4, 5, 2]
    local = evaluate(noisy_but_deterministic, bench, 0, ids, n_workers=0, max_steps=15)
    remote = evaluate(noisy_but_deterministic, bench, 0, ids, n_workers=3, max_steps=15, pool=pool)
    assert local.successes == remote.successes and local.lengths == remote.lengths
    assert 0 < local.success_rate < 1


def test_settle_steps_are_not_policy_steps():
    bench = ToyBench()
    seen = []

    def record(obs_batch):
        seen.append(obs_batch["gripper_states"][:, 0].copy())  # env step counter
        return go_right(obs_batch)

    evaluate(record, bench, 0, [0], settle_steps=3, max_steps=5)
    assert seen[0][0] == 3  # the first observation the policy sees comes after 3 no-op steps


def test_env_truncation_ends_episode():
    bench = ToyBench(max_episode_steps=3)
    result = evaluate(go_right, bench, 0, [4], max_steps=50, settle_steps=0)
    assert result.successes == [False] and result.lengths == [3]


def test_wrong_action_shape_is_a_clear_error(pool):
    bench = ToyBench()
    with pytest.raises(ValueError, match=r"shape \(3, 6\); expected \(3, 7\)"):
        evaluate(lambda b: np.zeros((3, 6)), bench, 0, [0, 1, 2], n_workers=3, pool=pool)
    with pytest.raises(ValueError, match="NaN"):
        evaluate(lambda b: np.full((1, 7), np.nan), bench, 0, [0])
    # the pool is still usable afterwards
    assert evaluate(go_right, bench, 0, [0, 1], n_workers=2, pool=pool).successes == [True, True]


def test_bad_settings_are_rejected():
    bench = ToyBench(n_init=6)
    with pytest.raises(ValueError, match=r"init states 0..5; got \[6\]"):
        evaluate(go_right, bench, 0, [1, 6])
    with pytest.raises(ValueError, match="max_steps"):
        evaluate(go_right, bench, 0, [1], max_steps=0)
    with pytest.raises(IndexError):
        evaluate(go_right, bench, 5, [1])


def test_worker_error_names_task_and_init_state(pool):
    bench = ToyBench(fail_init=4)
    with pytest.raises(
        EvaluationError, match=r"toy task 1 \(reach_1\), init state 4.*simulated reset failure"
    ):
        evaluate(go_right, bench, 1, [2, 3, 4], n_workers=3, pool=pool)
    with pytest.raises(EvaluationError, match=r"init state 4.*simulated reset failure"):
        evaluate(go_right, bench, 1, [4])  # in-process too


def test_worker_crash_names_task_and_init_state(pool):
    bench = ToyBench(crash_init=1)
    with pytest.raises(EvaluationError, match=r"toy task 0 \(reach_0\), init state 1.*died \(exit code 3\)"):
        evaluate(go_right, bench, 0, [0, 1, 2], n_workers=2, pool=pool)
    # a fresh worker replaces the dead one
    result = evaluate(go_right, ToyBench(), 0, [0, 1, 2], n_workers=2, pool=pool)
    assert result.successes == [True, True, True]


class DiesOnBuild(ToyBench):
    def make_env(self, k, image_size=128, **kwargs):
        os._exit(5)


def test_worker_dying_at_env_build_is_reported(pool):
    with pytest.raises(
        EvaluationError, match=r"toy task 0 \(reach_0\): make env failed.*exit code 5\) before"
    ):
        evaluate(go_right, DiesOnBuild(), 0, [0], n_workers=1, pool=EnvPool())


def test_episode_seed_depends_on_init_state_only(pool):
    bench = ToyBench()
    first_jitter: dict[tuple, float] = {}

    def capture(obs_batch, run):
        for episode, step, jitter in zip(
            obs_batch["episode"], obs_batch["step"], obs_batch["gripper_states"][:, 1]
        ):
            if step == 0:
                first_jitter[run, result_ids[run][episode]] = float(jitter)
        return go_right(obs_batch)

    result_ids = {0: [3, 1, 0], 2: [0, 1, 3]}
    for n_workers, ids in result_ids.items():
        evaluate(
            lambda b, r=n_workers: capture(b, r), bench, 0, ids, n_workers=n_workers, max_steps=2, pool=pool
        )
    for init_id in (0, 1, 3):
        assert first_jitter[0, init_id] == first_jitter[2, init_id] != 0
    assert first_jitter[0, 0] != first_jitter[0, 1]


def test_videos_are_recorded_upright(tmp_path):
    bench = ToyBench()
    result = evaluate(go_right, bench, 0, [0, 2], image_size=16, video_episodes=[1], settle_steps=0)
    frames = result.videos[1]
    assert set(result.videos) == {1} and frames.shape == (1 + result.lengths[1], 16, 16, 3)
    path = save_video(frames, tmp_path / "episode.mp4")
    assert path.stat().st_size > 0

    class Flipped(ToyBench):
        image_convention = "flipped"

        def make_env(self, k, image_size=128, **kwargs):
            env = super().make_env(k, image_size, **kwargs)
            obs_fn = env._obs

            def gradient_obs():
                obs = obs_fn()
                obs["agentview_rgb"] = np.repeat(
                    np.arange(image_size, dtype=np.uint8), image_size * 3
                ).reshape(image_size, image_size, 3)
                return obs

            env._obs = gradient_obs
            return env

    frames = evaluate(go_right, Flipped(), 0, [0], image_size=8, video_episodes=[0]).videos[0]
    assert frames[0, 0, 0, 0] == 7  # row 0 of a flipped render is the bottom: videos are turned upright


class RecordingPolicy:
    """Duck-typed policy (train/eval like an nn.Module) that records the batches it is given."""

    def __init__(self):
        self.training, self.batches = True, []

    def train(self):
        self.training = True
        return self

    def eval(self):
        self.training = False
        return self

    def act(self, batch):
        import torch

        assert not self.training and not torch.is_grad_enabled()
        self.batches.append({k: v.clone() for k, v in batch.items()})
        n = batch["joint_states"].shape[0]
        out = torch.zeros(n, 7)
        out[:, 0] = torch.clamp(
            20 * (batch["joint_states"][:, -1, 1] - batch["joint_states"][:, -1, 0]), -1, 1
        )
        return out


@pytest.fixture()
def torch():
    import torch

    torch.set_num_threads(1)
    return torch


def test_policy_runner_batch_layout_history_and_padding(torch):
    from spread.evaluation import PolicyRunner

    policy = RecordingPolicy().train()
    runner = PolicyRunner(policy, torch.arange(5.0), seq_len=3)
    result = evaluate(runner, ToyBench(), 0, [0, 1], n_workers=0, image_size=4, settle_steps=0)
    assert result.successes == [True, True]
    assert policy.training  # restored after each call
    first, second = policy.batches[0], policy.batches[1]
    # windows grow up to seq_len without front padding, as LIBERO's latent queue: [o0], [o0, o1], ...
    assert first["agentview_rgb"].shape == (1, 1, 3, 4, 4) and first["agentview_rgb"].dtype == torch.float32
    assert first["joint_states"].shape == (1, 1, 3) and first["task_emb"].shape == (1, 5)
    assert torch.equal(first["task_emb"][0], torch.arange(5.0))
    assert second["joint_states"].shape == (1, 2, 3)
    assert second["joint_states"][0, 1, 0] == pytest.approx(0.05) and second["joint_states"][0, 0, 0] == 0
    assert max(b["joint_states"].shape[1] for b in policy.batches) == 3
    # images: uint8 HWC -> float CHW in [0, 1] (x = 0.05 -> level 5)
    assert second["agentview_rgb"][0, 1, 0, 0, 0] == pytest.approx(5 / 255)
    # the second episode starts with a fresh history (no frame of episode 0)
    new_episode = policy.batches[result.lengths[0]]
    assert new_episode["joint_states"].shape[1] == 1 and new_episode["joint_states"][0, 0, 0] == 0


def test_policy_runner_in_lockstep_batches(pool, torch):
    from spread.evaluation import PolicyRunner

    policy = RecordingPolicy()
    runner = PolicyRunner(policy, torch.zeros(1, 4), seq_len=10)
    result = evaluate(runner, ToyBench(), 0, [0, 3, 1], n_workers=3, image_size=4, pool=pool)
    assert result.successes == [True, True, True]
    # episode 0 (2 steps) leaves the batch first, then 2 (4 steps), then 1 (8 steps)
    assert [b["joint_states"].shape[0] for b in policy.batches] == [3, 3, 2, 2, 1, 1, 1, 1]
    assert len(runner._histories) == 1


class NoisyGMMPolicy(RecordingPolicy):
    """Stochastic duck-typed policy: a 2-mode GMM around go-right, sampled with ``sample_gmm``."""

    def act(self, batch, generator=None):
        import torch
        from torch import distributions as D

        from spread.models import sample_gmm

        self.batches.append(batch)
        n = batch["joint_states"].shape[0]
        joints = batch["joint_states"][:, -1]
        loc = torch.zeros(n, 2, 7)
        loc[:, 0, 0] = torch.clamp(20 * (joints[:, 1] - joints[:, 0]), -1, 1)
        loc[:, 1, 0] = 0.5
        components = D.Independent(D.Normal(loc, torch.full_like(loc, 0.3)), 1)
        dist = D.MixtureSameFamily(D.Categorical(logits=torch.tensor([1.0, 0.0]).expand(n, 2)), components)
        return sample_gmm(dist, generator).abs()  # never left of 0, where ToyEnv has no image


def test_policy_runner_seed_makes_actions_independent_of_batching(pool, torch):
    """Same seed: an episode takes the same actions alone, in lockstep with others, in any order."""

    def actions_by_init_state(ids, n_workers, seed):
        taken: dict[int, list] = {}

        class Recorder:
            runner = PolicyRunner(NoisyGMMPolicy(), torch.zeros(4), seq_len=3, seed=seed)

            def reset(self):
                self.runner.reset()

            def __call__(self, obs_batch):
                actions = self.runner(obs_batch)
                for init_id, action in zip(obs_batch["init_state"], actions):
                    taken.setdefault(int(init_id), []).append(action.copy())
                return actions

        torch.manual_seed(0)  # the global stream, for the runs without a seed
        evaluate(Recorder(), ToyBench(), 0, ids, n_workers=n_workers, image_size=4, max_steps=12, pool=pool)
        return {k: np.stack(v) for k, v in taken.items()}

    from spread.evaluation import PolicyRunner

    alone = actions_by_init_state([0, 1, 2, 3], 0, seed=11)
    side_by_side = actions_by_init_state([3, 1, 2, 0], 3, seed=11)
    for init_id in range(4):
        np.testing.assert_array_equal(alone[init_id], side_by_side[init_id])
    assert not np.array_equal(alone[0][:3], alone[1][:3])  # each episode has its own stream
    other_seed = actions_by_init_state([0], 0, seed=12)
    assert not np.array_equal(alone[0][:3], other_seed[0][:3])
    # without a seed the episodes share torch's global stream, which batching interleaves
    unseeded_alone = actions_by_init_state([0, 1, 2, 3], 0, seed=None)
    unseeded_batched = actions_by_init_state([0, 1, 2, 3], 3, seed=None)
    assert not all(np.array_equal(unseeded_alone[k], unseeded_batched[k]) for k in range(4))


def test_policy_runner_errors(torch):
    import numpy as np

    from spread.evaluation import PolicyRunner

    runner = PolicyRunner(RecordingPolicy(), torch.zeros(4), seq_len=2)
    frame = {
        key: np.zeros((4, 4, 3), np.uint8) if "rgb" in key else np.zeros(3, np.float32)
        for key in runner.obs_keys
    }
    frame["joint_states"] = np.array([0.0, np.nan, 0.0], np.float32)
    with pytest.raises(ValueError, match="observation 'joint_states' holds NaN"):
        runner.make_batch([[frame]])

    with pytest.raises(ValueError, match="seq_len"):
        PolicyRunner(RecordingPolicy(), torch.zeros(4), seq_len=0)
    with pytest.raises(TypeError, match="RecordingPolicy.act takes no `generator`.*seed=None"):
        PolicyRunner(RecordingPolicy(), torch.zeros(4), seed=0)
    with pytest.raises(ValueError, match="text_embedding"):
        PolicyRunner(RecordingPolicy(), torch.zeros(2, 4))

    class WrongShape(RecordingPolicy):
        def act(self, batch):
            return torch.zeros(batch["task_emb"].shape[0], 6)

    runner = PolicyRunner(WrongShape(), torch.zeros(4))
    with pytest.raises(ValueError, match=r"policy.act returned shape \(1, 6\)"):
        evaluate(runner, ToyBench(), 0, [0])
    with pytest.raises(KeyError, match="eye_in_hand_rgb"):
        PolicyRunner(RecordingPolicy(), torch.zeros(4))({"agentview_rgb": np.zeros((1, 2, 2, 3), np.uint8)})


# ------------------------------------------------------------------ on the embedded tabletop benchmark


def smooth_policy(obs_batch):
    """Deterministic function of the observation only (so batching cannot change an episode)."""
    joints = obs_batch["joint_states"].astype(np.float64)
    actions = np.tanh(np.sin(3.0 * joints[:, :1] + np.arange(7)) + 0.3)
    actions[:, 6] = -1.0
    return actions.astype(np.float32)


def test_tabletop_in_process_and_workers_give_identical_episodes(pool):
    pytest.importorskip("spread.benchmarks.tabletop")
    from spread.benchmarks import get_benchmark

    bench = get_benchmark("tabletop_object")
    kwargs = dict(init_state_ids=[0, 3], image_size=32, max_steps=15, video_episodes=[0, 1])
    local = evaluate(smooth_policy, bench, 2, n_workers=0, **kwargs)
    remote = evaluate(smooth_policy, bench, 2, n_workers=2, pool=pool, **kwargs)
    assert local.lengths == remote.lengths == [15, 15] and local.successes == remote.successes
    for episode in (0, 1):
        assert local.videos[episode].shape == (16, 32, 32, 3)
        np.testing.assert_array_equal(local.videos[episode], remote.videos[episode])
    assert not np.array_equal(local.videos[0][0], local.videos[1][0])  # different init states


def test_tabletop_films_at_the_video_size_and_the_policy_sees_the_same(pool):
    """Films render the agentview camera at video_size (a size a person can watch); the policy's
    observations, and so the episodes, are those of an unfilmed evaluation."""
    pytest.importorskip("spread.benchmarks.tabletop")
    from spread.benchmarks import get_benchmark

    seen = {}

    def recording(name):
        def policy(obs_batch):
            seen.setdefault(name, []).append({k: v for k, v in obs_batch.items() if k != "video_rgb"})
            return smooth_policy(obs_batch)

        return policy

    bench = get_benchmark("tabletop_goal")
    kwargs = dict(init_state_ids=[1], image_size=32, max_steps=6)
    plain = evaluate(recording("plain"), bench, 0, n_workers=0, **kwargs)
    filmed = evaluate(
        recording("filmed"), bench, 0, n_workers=1, pool=pool, video_episodes=[0], video_size=128, **kwargs
    )
    assert filmed.videos[0].shape == (7, 128, 128, 3) and filmed.lengths == plain.lengths
    for a, b in zip(seen["plain"], seen["filmed"], strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    # what the film shows is the policy's agentview, at 4x the resolution
    small = filmed.videos[0][0].reshape(32, 4, 32, 4, 3).mean(axis=(1, 3))
    assert np.abs(small - seen["plain"][0]["agentview_rgb"][0]).mean() < 20


class CountingBench(ToyBench):
    builds = 0

    def make_env(self, k, image_size=128, **kwargs):
        CountingBench.builds += 1
        return super().make_env(k, image_size, **kwargs)


def test_in_process_env_is_reused_and_dropped_after_a_failure():
    CountingBench.builds = 0
    bench = CountingBench(fail_init=5)
    for _ in range(3):
        assert evaluate(go_right, bench, 0, [0, 1]).successes == [True, True]
    assert CountingBench.builds == 1
    evaluate(go_right, bench, 1, [0])  # another task: another env
    assert CountingBench.builds == 2
    with pytest.raises(EvaluationError, match="init state 5"):
        evaluate(go_right, bench, 1, [5])
    evaluate(go_right, bench, 1, [0])  # the env that failed is not reused
    assert CountingBench.builds == 3


def test_pool_closes_fast_and_survives_an_interrupt():
    import time

    pool = EnvPool()
    calls = []

    def interrupted(obs_batch):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return go_right(obs_batch)

    with pytest.raises(KeyboardInterrupt):
        evaluate(interrupted, ToyBench(), 0, [2, 3], n_workers=2, pool=pool)
    # workers that may hold unread answers are not reused: they were stopped, fresh ones take over
    assert pool.size == 2 and not any(worker.alive() for worker in pool._workers)
    assert evaluate(go_right, ToyBench(), 0, [2, 3], n_workers=2, pool=pool).successes == [True, True]
    processes = [w.process for w in pool.acquire(2)]
    started = time.perf_counter()
    pool.close()
    assert time.perf_counter() - started < 5.0 and not any(p.is_alive() for p in processes)


def test_policy_runner_token_queue_matches_full_windows(torch):
    """Queued per-step tokens give the same actions as re-encoding whole windows (eval mode is exact)."""
    from spread.evaluation import PolicyRunner
    from spread.models import PolicyConfig, ResNetTPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig.small(image_size=16, joint_dim=3, gripper_dim=2, text_dim=5, seq_len=3)
    policy = ResNetTPolicy(cfg).eval()  # the runner would put a real policy in eval mode itself

    class WindowOnly:  # the same policy seen through act() only: no token cache
        training = False

        def eval(self):
            return self

        def act(self, batch):
            torch.manual_seed(1)
            return policy.act(batch)

    class Cached(WindowOnly):
        encode_tokens = staticmethod(policy.encode_tokens)

        def act_from_tokens(self, tokens):
            torch.manual_seed(1)
            return policy.act_from_tokens(tokens)

    rng = np.random.default_rng(0)
    cached, plain = (
        PolicyRunner(Cached(), torch.ones(5), seq_len=3),
        PolicyRunner(WindowOnly(), torch.ones(5), seq_len=3),
    )
    assert cached.caches_tokens and not plain.caches_tokens
    for step in range(5):  # windows of length 1, 2, 3, 3, 3
        obs = {
            "agentview_rgb": rng.integers(0, 255, (2, 16, 16, 3), dtype=np.uint8),
            "eye_in_hand_rgb": rng.integers(0, 255, (2, 16, 16, 3), dtype=np.uint8),
            "joint_states": rng.normal(size=(2, 3)).astype(np.float32),
            "gripper_states": rng.normal(size=(2, 2)).astype(np.float32),
            "episode": np.array([0, 1]),
            "step": np.array([step, step]),
        }
        np.testing.assert_allclose(cached(obs), plain(obs), atol=1e-5)


def test_policy_runner_acts_in_eval_mode_and_restores_each_module(torch):
    """Every module is in eval mode while the policy acts; afterwards each keeps its own mode
    (here a BatchNorm a method froze in eval inside a training policy), not the policy's."""
    from spread.evaluation import PolicyRunner
    from spread.models import PolicyConfig, ResNetTPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig.small(image_size=16, joint_dim=3, gripper_dim=2, text_dim=5, seq_len=3)
    policy = ResNetTPolicy(cfg).train()
    frozen = next(m for m in policy.modules() if isinstance(m, torch.nn.BatchNorm2d))
    frozen.eval()
    seen = []
    hooks = [m.register_forward_hook(lambda m, i, o: seen.append(m.training)) for m in policy.modules()]
    runner = PolicyRunner(policy, torch.ones(5), seq_len=3)
    rng = np.random.default_rng(0)
    obs = {
        "agentview_rgb": rng.integers(0, 255, (2, 16, 16, 3), dtype=np.uint8),
        "eye_in_hand_rgb": rng.integers(0, 255, (2, 16, 16, 3), dtype=np.uint8),
        "joint_states": rng.normal(size=(2, 3)).astype(np.float32),
        "gripper_states": rng.normal(size=(2, 2)).astype(np.float32),
    }
    runner(obs)
    for hook in hooks:
        hook.remove()
    assert seen and not any(seen)
    assert not frozen.training
    assert all(m.training for m in policy.modules() if m is not frozen)
