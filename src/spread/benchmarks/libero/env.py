"""A gymnasium view of one LIBERO task (``OffScreenRenderEnv`` underneath).

What it adds to LIBERO's own env: the observation keys of LIBERO's datasets, float32 proprio,
``info["success"]`` from the task's goal predicate, ``reset(options={"init_state": i})`` pinned to
the official init states, a fast reset that reuses the loaded model (``hard_reset=False`` followed
by ``set_init_state``; ``tests/test_libero.py`` checks it gives the hard reset's observation), and
an optional fast-render mode whose results are marked ``official = False``.
"""

from __future__ import annotations

import contextlib

import gymnasium as gym
import numpy as np

from spread.benchmarks.base import ACTION_DIM

# LIBERO env key -> dataset key (LIBERO's obs_key_mapping, reversed)
OBS_KEY_MAP = {
    "agentview_image": "agentview_rgb",
    "robot0_eye_in_hand_image": "eye_in_hand_rgb",
    "robot0_joint_pos": "joint_states",
    "robot0_gripper_qpos": "gripper_states",
    "robot0_eef_pos": "ee_pos",
}
CAMERAS = ("agentview", "robot0_eye_in_hand")
# demonstration starts are sampled with seeds offset by this, far from any seed LIBERO used
DEMO_SEED_OFFSET = 1_000_003
# the arm's start noise in LIBERO's official init states: robosuite's "default" initialization
# noise (gaussian, rad), which LIBERO's BDDLBaseDomain asks for; measured std there 0.019-0.020
ROBOT_INIT_NOISE = 0.02


def _quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """robosuite's quat2axisangle (what LIBERO's datasets store as ee_ori)."""
    quat = np.array(quat_xyzw, dtype=np.float64)
    quat[3] = np.clip(quat[3], -1.0, 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return quat[:3] * 2.0 * np.arccos(quat[3]) / den


def apply_fast_render(sim) -> None:
    """Cheaper pictures on CPU renderers: no shadows, reflections or multisampling.

    Shadows dominate llvmpipe's cost; the result is not the official rendering.
    """
    import mujoco

    context = sim._render_context_offscreen
    if context is None:
        return
    sim.model._model.vis.quality.offsamples = 0
    sim.model._model.vis.quality.shadowsize = 0
    context.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    # the multisample buffer is fixed when the MjrContext is made: make it again
    context.gl_ctx.make_current()
    context.con.free()
    context._set_mujoco_context_and_buffers()


class LiberoEnv(gym.Env):
    """One LIBERO task. Actions: (7,) OSC_POSE deltas + gripper in [-1, 1] (-1 open, +1 close)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        bddl_file: str,
        init_states: np.ndarray,
        image_size: int = 128,
        max_steps: int = 600,
        settle_steps: int = 5,
        fast_reset: bool = True,
        fast_render: bool = False,
        cameras: bool = True,
        task_name: str = "",
        language: str = "",
    ):
        from libero.libero.envs import OffScreenRenderEnv

        if image_size <= 0:
            raise ValueError(f"image_size must be positive; got {image_size}")
        init_states = np.asarray(init_states, dtype=np.float64)
        if init_states.ndim != 2:
            raise ValueError(f"init_states must be (n_init, state_dim); got shape {init_states.shape}")
        self._init_states = init_states
        self.image_size = image_size
        self.max_steps = max_steps
        self.settle_steps = settle_steps
        self.fast_reset = fast_reset
        self.fast_render = fast_render
        self.cameras = cameras
        # results from the fast-render mode are not comparable with published LIBERO numbers
        self.official = not fast_render
        self.task_name = task_name
        self.language = language
        self.libero = OffScreenRenderEnv(
            bddl_file_name=bddl_file,
            camera_heights=image_size,
            camera_widths=image_size,
            use_camera_obs=cameras,
            has_offscreen_renderer=cameras,
            camera_names=list(CAMERAS) if cameras else [],
            # episodes end here (max_steps + settle_steps), never inside robosuite
            ignore_done=True,
        )
        self._rendered_sim = None
        self._steps = 0
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.observation_space = self._make_observation_space()

    # -------------------------------------------------------------------- properties
    @property
    def robosuite_env(self):
        """The robosuite environment (privileged simulator access for scripted experts)."""
        return self.libero.env

    @property
    def sim(self):
        return self.libero.env.sim

    @property
    def n_init_states(self) -> int:
        return len(self._init_states)

    def _make_observation_space(self) -> gym.spaces.Dict:
        size = self.image_size
        spaces = {
            "joint_states": gym.spaces.Box(-np.inf, np.inf, (7,), np.float32),
            "gripper_states": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            "ee_pos": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "ee_ori": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "ee_states": gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
        }
        if self.cameras:
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                spaces[key] = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        return gym.spaces.Dict(spaces)

    # -------------------------------------------------------------------- gym API
    def _convert_obs(self, raw: dict) -> dict:
        obs = {}
        for libero_key, key in OBS_KEY_MAP.items():
            if libero_key in raw:
                value = np.array(raw[libero_key])  # copy: robosuite reuses its buffers
                obs[key] = value if value.dtype == np.uint8 else value.astype(np.float32)
        ee_ori = _quat_to_axis_angle(raw["robot0_eef_quat"]).astype(np.float32)
        obs["ee_ori"] = ee_ori
        obs["ee_states"] = np.concatenate([obs["ee_pos"], ee_ori])
        return obs

    def _make_current(self) -> None:
        # robosuite renders into whichever GL context is current and never selects its own: with
        # several envs in one process (or after another env closed) pictures would be garbage
        context = self.sim._render_context_offscreen if self.cameras else None
        if context is not None:
            context.gl_ctx.make_current()

    def _ensure_render_mode(self) -> None:
        # a hard reset builds a new sim (and render context): re-apply the fast-render settings
        if self.fast_render and self.cameras and self._rendered_sim is not self.sim:
            apply_fast_render(self.sim)
            self._rendered_sim = self.sim

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to ``options["init_state"]``: an index into the official evaluation init states
        (``split="eval"``, the default) or into the demonstration stream (``split="demo"``: start
        ``i`` is a fresh placement from LIBERO's own sampler under seed ``DEMO_SEED_OFFSET + i``,
        never an official state); or to ``options["state"]`` (a flat simulator state). Without
        options: an official init state drawn with ``seed``. No settle steps are taken here (the
        evaluation loop takes ``settle_steps`` zero actions, as LIBERO's does)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"init_state", "split", "state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; use init_state, split or state")
        split = options.get("split", "eval")
        if split not in ("eval", "demo"):
            raise ValueError(f"unknown split {split!r}; use 'eval' or 'demo'")
        index = options.get("init_state")
        if index is not None and (isinstance(index, bool) or not isinstance(index, int | np.integer)):
            raise ValueError(f"init_state must be an integer index; got {index!r}")
        self.libero.env.hard_reset = not self.fast_reset
        if "state" in options:
            state = self._checked_state(options["state"])
            index = -1
        elif split == "demo":
            if index is None or index < 0:
                raise ValueError(f"a demo init_state must be a non-negative integer; got {index!r}")
            state = self._demo_state(int(index))
        else:
            if index is None:
                index = int(self.np_random.integers(len(self._init_states)))
            if not 0 <= index < len(self._init_states):
                n_init = len(self._init_states)
                raise ValueError(f"init_state must be an integer in [0, {n_init}); got {index!r}")
            state = self._init_states[int(index)]
        # LIBERO's init states do not hold the fixtures' poses (cabinet, stove, rack: model
        # constants that every reset re-samples within their regions); drawing that placement
        # from this env's generator makes an episode reproducible from its seed
        with _numpy_global_seed(int(self.np_random.integers(2**31))):
            self.libero.reset()
        self._ensure_render_mode()
        self._make_current()
        raw = self.libero.set_init_state(state)
        self._steps = 0
        success = bool(self.libero.check_success())
        info = {"init_state": int(index), "split": split, "success": success, "official": self.official}
        return self._convert_obs(raw), info

    def _checked_state(self, state) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64)
        if state.shape != self._init_states.shape[1:]:
            raise ValueError(
                f"state has shape {state.shape}; this task's states are {self._init_states.shape[1:]}"
            )
        if not np.all(np.isfinite(state)):
            raise ValueError("state contains NaN or infinite values")
        return state

    def _demo_state(self, index: int) -> np.ndarray:
        state = self.sample_init_states(1, seed=DEMO_SEED_OFFSET + index)[0]
        if np.abs(self._init_states - state).max(axis=1).min() < 1e-6:
            raise RuntimeError(f"demo init state {index} equals an official evaluation state")
        return state

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},); got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or infinite values")
        self._make_current()
        raw, reward, done, _ = self.libero.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        success = bool(done)  # LIBERO's step returns the goal predicate (_check_success) as done
        truncated = not success and self._steps >= self.max_steps + self.settle_steps
        info = {"success": success, "official": self.official}
        return self._convert_obs(raw), float(reward), success, truncated, info

    def get_state(self) -> np.ndarray:
        """Flat float64 simulator state, LIBERO's layout (what init states and ``states`` store)."""
        return np.array(self.sim.get_state().flatten(), dtype=np.float64)

    def check_success(self) -> bool:
        return bool(self.libero.check_success())

    def render(self):
        self._make_current()
        return self.sim.render(camera_name=CAMERAS[0], width=self.image_size, height=self.image_size)

    def sample_init_states(self, n: int, seed: int) -> np.ndarray:
        """Fresh starts drawn as LIBERO's official evaluation states were (for demonstrations, apart
        from those): a soft reset re-samples every object's placement from LIBERO's own sampler,
        then the arm is given the official states' start noise (``_official_robot_start``)."""
        if n <= 0:
            raise ValueError(f"n must be positive; got {n}")
        states = []
        with _numpy_global_seed(seed):
            for _ in range(n):
                self.libero.env.hard_reset = False
                self.libero.reset()
                self._official_robot_start()
                states.append(self.get_state())
        return np.stack(states)

    def _official_robot_start(self) -> None:
        """The arm at its initial joints plus gaussian noise of ROBOT_INIT_NOISE rad, as in the
        official init states. A soft reset alone leaves it exactly at its initial joints (LIBERO's
        env wrapper builds robosuite without initialization noise), a start no evaluation episode
        has; the gripper and every velocity it already leaves as the official states have them."""
        robot = self.libero.env.robots[0]
        arm = robot._ref_joint_pos_indexes
        self.sim.data.qpos[arm] = np.asarray(robot.init_qpos) + np.random.randn(len(arm)) * ROBOT_INIT_NOISE
        self.sim.forward()

    def close(self):
        if getattr(self, "libero", None) is not None:
            self.libero.close()
            self.libero = None


@contextlib.contextmanager
def _numpy_global_seed(seed: int):
    """Seed numpy's global generator (robosuite's placement samplers draw from it) for a block,
    then give the caller's generator state back."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)
