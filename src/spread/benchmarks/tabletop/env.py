"""The tabletop gymnasium env: gantry robot, end-effector delta actions, two cameras.

Actions (7,) in [-1, 1] as in LIBERO: (dx, dy, dz, droll, dpitch, dyaw, gripper). Position deltas
move the arm joints' position set-points by up to ``POS_STEP`` metres per step, ``dyaw`` turns
the wrist by up to ``YAW_STEP`` radians; roll and pitch are ignored (the gantry has no such
joints). Gripper as robosuite's (LIBERO's) Panda gripper: the sign of the command moves the finger
set-point towards closed (+) or open (-) by ``GRIPPER_SPEED`` of its [-1, 1] range per step
(open to closed in 8 steps), and 0 holds it.

Flat simulator state (``get_state`` / ``set_state`` / init states): ``[time, qpos, qvel, ctrl]``
in float64 — ctrl holds the actuator set-points, i.e. the controller's whole memory.
"""

from __future__ import annotations

import atexit
import os
import weakref

import gymnasium as gym
import mujoco
import numpy as np

from spread.benchmarks.tabletop.scene import (
    ARM_JOINTS,
    FINGER_JOINTS,
    FINGER_OPEN,
    HOME_QPOS,
    PHYSICS_DT,
    SceneSpec,
    build_mjcf,
)
from spread.benchmarks.tabletop.tasks import TaskDef

CONTROL_HZ = 20
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * PHYSICS_DT))
POS_STEP = 0.015  # metres of set-point motion per step at |action| = 1 (0.3 m/s)
YAW_STEP = 0.15  # radians per step at |action| = 1
# how far a set-point may lead the joint: bounds the push when the gripper is blocked
MAX_LEAD = 0.03
# robosuite's Panda gripper: sign(command) * 0.01 per 2 ms physics step = 0.25 per 20 Hz step.
# A one-step flicker of a sampled command (a GMM policy's) barely moves the fingers, where a
# set-point following the command's value dropped what they held (docs/tabletop.md, version 3)
GRIPPER_SPEED = 0.25
CAMERAS = ("agentview", "eye_in_hand")


# envs with a live renderer: closed at exit, before Python tears down the GL bindings (which
# otherwise prints EGL errors from the renderer's finaliser)
_LIVE_ENVS: weakref.WeakSet = weakref.WeakSet()
_exit_hook_registered = False


def _close_live_envs() -> None:
    for env in list(_LIVE_ENVS):
        env.close()


def _track_renderer(env) -> None:
    # registered after MuJoCo's own GL exit hook (made with the first context), so it runs first
    global _exit_hook_registered
    if not _exit_hook_registered:
        atexit.register(_close_live_envs)
        _exit_hook_registered = True
    _LIVE_ENVS.add(env)


def _close_renderer(renderer) -> None:
    try:
        renderer.close()
    except Exception:  # noqa: BLE001
        # The EGL display was terminated first (e.g. by another library's exit hook in the same
        # process, as robosuite's); the context died with it. Disarm the renderer's and the
        # context's finalisers so they do not raise the same error again at teardown.
        context = getattr(renderer, "_gl_context", None)
        if context is not None:
            context._context = None
        renderer._gl_context = None
        renderer._mjr_context = None


def _quat_yaw(q: np.ndarray) -> float:
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class TabletopEnv(gym.Env):
    """One task of a tabletop suite. Build it through ``bench.make_env(k)``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: TaskDef,
        init_states: np.ndarray,
        image_size: int = 128,
        max_steps: int = 250,
        demo_state_fn=None,
        render_mode: str | None = "rgb_array",
        video_size: int | None = None,
    ):
        for name, size in (("image_size", image_size), ("video_size", video_size)):
            if size is not None and (not isinstance(size, int | np.integer) or not 8 <= size <= 1024):
                raise ValueError(f"{name} must be an integer in [8, 1024]; got {size!r}")
        self.task = task
        self.image_size = int(image_size)
        # a third view for films only: the agentview camera at a size a person can watch, whatever
        # size the policy sees (observation key "video_rgb")
        self.video_size = None if video_size is None else int(video_size)
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self._init_states = np.asarray(init_states, dtype=np.float64)
        self._demo_state_fn = demo_state_fn
        buffer = max(self.image_size, self.video_size or 0)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(task.scene, buffer))
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        self._video_renderer = None
        self._steps = 0
        self._index_model()
        s = self.image_size
        image = gym.spaces.Box(0, 255, (s, s, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "agentview_rgb": image,
                "eye_in_hand_rgb": image,
                # joint positions scaled to their limits; finger travel as a fraction of fully open
                "joint_states": gym.spaces.Box(-1.0, 1.0, (len(ARM_JOINTS),), np.float32),
                "gripper_states": gym.spaces.Box(-0.25, 1.25, (2,), np.float32),  # soft limits
                "ee_pos": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            }
        )
        if self.video_size is not None:
            v = self.video_size
            self.observation_space["video_rgb"] = gym.spaces.Box(0, 255, (v, v, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)

    # ------------------------------------------------------------------ model bookkeeping
    def _index_model(self) -> None:
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self._arm_qadr = np.array([m.jnt_qposadr[jid(j)] for j in ARM_JOINTS])
        self._finger_qadr = np.array([m.jnt_qposadr[jid(j)] for j in FINGER_JOINTS])
        self._arm_range = np.array([m.jnt_range[jid(j)] for j in ARM_JOINTS])
        self._grasp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grasp")
        self._finger_geoms = {
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("finger_left_pad", "finger_right_pad")
        }
        self._free_qadr = {}
        for name in self.movable_names():
            self._free_qadr[name] = m.jnt_qposadr[jid(f"{name}_joint")]
        self._body = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(m.nbody) if b > 0}
        self.state_dim = 1 + m.nq + m.nv + m.nu

    def movable_names(self) -> list[str]:
        scene: SceneSpec = self.task.scene
        return [o.name for o in scene.objects] + [f.name for f in scene.fixtures if f.movable]

    # ------------------------------------------------------------------ state
    def get_state(self) -> np.ndarray:
        d = self.data
        return np.concatenate([[d.time], d.qpos, d.qvel, d.ctrl]).astype(np.float64)

    def set_state(self, state) -> None:
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_dim,):
            raise ValueError(
                f"{self.task.name}: state must have shape ({self.state_dim},); got {state.shape}"
            )
        if not np.all(np.isfinite(state)):
            raise ValueError(f"{self.task.name}: state contains NaN or inf")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.time = state[0]
        d.qpos[:] = state[1 : 1 + m.nq]
        d.qvel[:] = state[1 + m.nq : 1 + m.nq + m.nv]
        d.ctrl[:] = state[1 + m.nq + m.nv :]
        mujoco.mj_forward(m, d)

    def home_state(self) -> np.ndarray:
        """Robot at home with open fingers, every body at its model default pose."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_qadr] = HOME_QPOS
        d.qpos[self._finger_qadr] = FINGER_OPEN
        d.ctrl[: len(ARM_JOINTS)] = HOME_QPOS
        d.ctrl[len(ARM_JOINTS) :] = FINGER_OPEN
        mujoco.mj_forward(m, d)
        return self.get_state()

    def body_pose(self, name: str) -> tuple[np.ndarray, float]:
        """World position and yaw of a body (privileged: for experts, predicates and tests)."""
        b = self._body[name]
        return self.data.xpos[b].copy(), _quat_yaw(self.data.xquat[b])

    def set_body_pose(self, name: str, xyz, yaw: float = 0.0) -> None:
        """Place a movable body at rest (used to sample init states and build test states)."""
        a = self._free_qadr[name]
        self.data.qpos[a : a + 3] = xyz
        self.data.qpos[a + 3 : a + 7] = _yaw_quat(yaw)
        mujoco.mj_forward(self.model, self.data)

    @property
    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._grasp_site].copy()

    @property
    def ee_yaw(self) -> float:
        return float(self.data.qpos[self._arm_qadr[3]])

    @property
    def finger_pos(self) -> np.ndarray:
        return self.data.qpos[self._finger_qadr].copy()

    def touching_fingers(self, name: str) -> int:
        """How many finger pads touch body ``name`` (0, 1 or 2)."""
        n = self.data.ncon
        if n == 0:
            return 0
        # whole-array reads: a Python loop over contact structs costs ~1 ms per call
        g1, g2 = self.data.contact.geom1[:n], self.data.contact.geom2[:n]
        body = self._body[name]
        touching = set()
        for finger in self._finger_geoms:
            hit = ((g1 == finger) & (self.model.geom_bodyid[g2] == body)) | (
                (g2 == finger) & (self.model.geom_bodyid[g1] == body)
            )
            if hit.any():
                touching.add(finger)
        return len(touching)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"init_state", "split", "state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; use init_state, split or state")
        if "state" in options:
            state = options["state"]
        elif "init_state" in options:
            state = self._indexed_state(options["init_state"], options.get("split", "eval"))
        elif self._demo_state_fn is not None:
            # no pin: a fresh demo-split state drawn from the env's seeded generator
            state = self._demo_state_fn(int(self.np_random.integers(2**31)))
        else:
            raise ValueError(
                f"{self.task.name}: pass options={{'init_state': i}} (this env has no demo states)"
            )
        self.set_state(state)
        self._steps = 0
        return self._observation(), {"success": self.success()}

    def _indexed_state(self, i, split: str) -> np.ndarray:
        if not isinstance(i, int | np.integer) or isinstance(i, bool):
            raise TypeError(f"init_state must be an integer index; got {type(i).__name__}")
        if split == "eval":
            if not 0 <= i < len(self._init_states):
                raise IndexError(
                    f"{self.task.name}: init_state {i} out of range; there are {len(self._init_states)} "
                    f"evaluation init states (0..{len(self._init_states) - 1})"
                )
            return self._init_states[i]
        if split == "demo":
            if self._demo_state_fn is None:
                raise ValueError(f"{self.task.name}: this env was built without demo init states")
            return self._demo_state_fn(int(i))
        raise ValueError(f"unknown split {split!r}; use 'eval' or 'demo'")

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(
                f"action must have shape (7,) (dx, dy, dz, droll, dpitch, dyaw, gripper); got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        a = np.clip(a, -1.0, 1.0)
        d = self.data
        q = d.qpos[self._arm_qadr]
        delta = np.array([a[0] * POS_STEP, a[1] * POS_STEP, a[2] * POS_STEP, a[5] * YAW_STEP])
        target = d.ctrl[:4] + delta
        lead = np.array([MAX_LEAD, MAX_LEAD, MAX_LEAD, 3 * YAW_STEP])
        target = np.clip(target, q - lead, q + lead)
        d.ctrl[:4] = np.clip(target, self._arm_range[:, 0], self._arm_range[:, 1])
        # the finger set-point is the gripper's memory (in ctrl, so in the state): -1 open .. +1 closed
        closure = 1.0 - 2.0 * d.ctrl[4] / FINGER_OPEN
        per_substep = GRIPPER_SPEED / N_SUBSTEPS * np.sign(a[6])
        for _ in range(N_SUBSTEPS):
            closure = min(max(closure + per_substep, -1.0), 1.0)
            d.ctrl[4:6] = FINGER_OPEN * (1.0 - closure) / 2.0
            mujoco.mj_step(self.model, d)
        self._steps += 1
        success = self.success()
        truncated = self._steps >= self.max_steps and not success
        return self._observation(), float(success), success, truncated, {"success": success}

    # ------------------------------------------------------------------ goal predicate
    def success(self) -> bool:
        from spread.benchmarks.tabletop.predicates import goal_satisfied

        return goal_satisfied(self, self.task)

    # ------------------------------------------------------------------ observation / rendering
    def _observation(self) -> dict:
        agent, wrist = self.render_cameras()
        obs = {
            "agentview_rgb": agent,
            "eye_in_hand_rgb": wrist,
            "joint_states": self.normalized_joints().astype(np.float32),
            "gripper_states": (self.finger_pos / FINGER_OPEN).astype(np.float32),
            "ee_pos": self.ee_pos.astype(np.float32),
        }
        if self.video_size is not None:
            obs["video_rgb"] = self.render_video_frame()
        return obs

    def normalized_joints(self) -> np.ndarray:
        """Arm joint positions mapped from their limits to [-1, 1].

        Raw, they span a few centimetres (std 0.04-0.11 m over a demo set); a policy's MLP on
        such inputs learnt no usable dependence on them (measured in docs/tabletop.md), so the
        observation carries them scaled, as the gripper's finger travel is (0 closed, 1 open).
        """
        lo, hi = self._arm_range[:, 0], self._arm_range[:, 1]
        return 2.0 * (self.data.qpos[self._arm_qadr] - lo) / (hi - lo) - 1.0

    def _ensure_renderer(self):
        if self._renderer is None:
            # geom group 3 (palm and wrist) is drawn for agentview only: it would fill the wrist view
            self._scene_options = {}
            for cam in CAMERAS:
                opt = mujoco.MjvOption()
                opt.geomgroup[3] = cam == "agentview"
                self._scene_options[cam] = opt
            try:
                self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
                _track_renderer(self)
            except Exception as exc:  # noqa: BLE001 - re-raised with the fix
                raise RuntimeError(
                    "MuJoCo could not create an offscreen renderer (MUJOCO_GL="
                    f"{os.environ.get('MUJOCO_GL', 'unset')}). On a headless machine install Mesa "
                    "(Debian: libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6) and set MUJOCO_GL=egl "
                    "(or osmesa) before MuJoCo is first imported: export it in the shell, or import "
                    "spread.benchmarks.tabletop before mujoco, which sets it when unset."
                ) from exc
        return self._renderer

    def render_cameras(self) -> tuple[np.ndarray, np.ndarray]:
        """Both camera images, upright (row 0 = top), uint8 (H, W, 3)."""
        r = self._ensure_renderer()
        frames = []
        for cam in CAMERAS:
            r.update_scene(self.data, camera=cam, scene_option=self._scene_options[cam])
            frames.append(r.render().copy())
        return frames[0], frames[1]

    def render_video_frame(self) -> np.ndarray:
        """The agentview camera at ``video_size``, upright, uint8 (V, V, 3)."""
        self._ensure_renderer()  # the scene options
        if self._video_renderer is None:
            self._video_renderer = mujoco.Renderer(self.model, self.video_size, self.video_size)
        r = self._video_renderer
        r.update_scene(self.data, camera="agentview", scene_option=self._scene_options["agentview"])
        return r.render().copy()

    def render(self):
        r = self._ensure_renderer()
        r.update_scene(self.data, camera="agentview", scene_option=self._scene_options["agentview"])
        return r.render().copy()

    def close(self):
        renderers = (self._renderer, getattr(self, "_video_renderer", None))
        self._renderer = self._video_renderer = None
        for renderer in renderers:
            if renderer is not None:
                _close_renderer(renderer)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown may have torn GL down already
            pass

    # ------------------------------------------------------------------ pickling (spawned workers)
    def __getstate__(self):
        return {
            "task": self.task,
            "init_states": self._init_states,
            "image_size": self.image_size,
            "max_steps": self.max_steps,
            "demo_state_fn": self._demo_state_fn,
            "render_mode": self.render_mode,
            "video_size": self.video_size,
            "sim_state": self.get_state(),
        }

    def __setstate__(self, s):
        sim_state = s.pop("sim_state")
        self.__init__(**s)
        self.set_state(sim_state)
