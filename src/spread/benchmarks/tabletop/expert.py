"""Scripted experts: small state machines over privileged simulator state.

They command the same 7-D actions a policy does. Each episode draws its own hover height,
speed, grasp and place offsets and adds Gaussian action noise, so demonstrations vary; when an
object slips out of the fingers (or a push drifts off line) the expert goes back and tries again.
"""

from __future__ import annotations

import numpy as np

from spread.benchmarks.tabletop.env import POS_STEP, YAW_STEP
from spread.benchmarks.tabletop.predicates import BUTTON_PRESSED, _fixture, _footprint, _object
from spread.benchmarks.tabletop.scene import BASKET_FLOOR, FINGER_OPEN, FINGER_PAD_HALF
from spread.benchmarks.tabletop.tasks import TaskDef

PAD_HALF_Z = FINGER_PAD_HALF[2]
PUSH_Z = PAD_HALF_Z + 0.006  # grasp-point height for pushing: finger tips just off the table
# fingers closed for pushing: the gripper integrates the sign of its command (robosuite's), so a
# part-closed posture would need a held 0, which a sampled policy command never is
PUSH_GRIPPER = 1.0


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _distance_to(spec, centre, point) -> float:
    """Distance from a point to a body's footprint (baskets and crates are axis-aligned boxes)."""
    kind, half = _footprint(spec)
    d = np.abs(np.asarray(point) - centre)
    if kind == "box":
        return float(np.linalg.norm(np.maximum(d - np.array(half), 0.0)))
    return float(np.linalg.norm(d) - half[0])


def _wrap(angle: float, period: float) -> float:
    """Angle difference folded into [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


class ScriptedExpert:
    """``reset(env, rng)`` once per episode, then ``act(obs, env) -> (7,) action``."""

    def __init__(self, task: TaskDef):
        self.task = task
        self.goal = task.goal
        self.rng = np.random.default_rng(0)
        self.phase = "approach"

    # ------------------------------------------------------------------ episode setup
    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        self.rng = rng if rng is not None else np.random.default_rng()
        r = self.rng
        self.phase = "approach"
        self.timer = 0
        self.retries = 0
        self.hover = r.uniform(0.1, 0.14)
        self.speed = r.uniform(0.7, 1.0)
        self.noise = r.uniform(0.03, 0.12)
        self.grasp_offset = r.uniform(-0.004, 0.004, 2)
        self.place_offset = r.uniform(-1.0, 1.0, 2)  # scaled per receptacle in _place_target
        self.close_steps = int(r.integers(9, 13))  # the fingers take 8 steps from open to closed
        self.grasp_yaw = None  # chosen when an approach starts
        self.push_start = None  # likewise: where behind the object a push starts
        self.stall, self.last_z = 0, np.inf  # descent progress, to notice a blocked finger
        self.blocked_starts: set[tuple[float, float]] = set()  # push starts found occupied

    # ------------------------------------------------------------------ helpers
    def _setpoint(self, env) -> np.ndarray:
        """Where the grasp point is being commanded to (the arm set-point, not its lagging pose)."""
        offset = env.ee_pos - env.data.qpos[env._arm_qadr[:3]]
        return env.data.ctrl[:3] + offset

    def _move(self, env, target, yaw_err: float = 0.0, gripper: float = -1.0, speed: float | None = None):
        speed = self.speed if speed is None else speed
        a = np.zeros(7)
        a[:3] = np.clip((np.asarray(target) - self._setpoint(env)) / POS_STEP, -speed, speed)
        a[:3] += self.rng.normal(0.0, self.noise, 3)
        a[5] = np.clip(yaw_err / YAW_STEP, -1.0, 1.0)
        # Hand jitter on roll and pitch too (the gantry ignores them), as in teleoperated data. A
        # dimension that is exactly 0 in every demo lets the GMM's scale there collapse to its floor;
        # the 1/sigma^2 gradients of that dimension then swamp every other one and BC learns
        # nothing (measured: 1500 steps, no input-dependent action fitted; with jitter it fits).
        a[3:5] = self.rng.normal(0.0, self.noise, 2)
        a[6] = gripper
        return np.clip(a, -1.0, 1.0)

    def _grasp_yaw(self, env, name: str, yaw: float, step: float) -> float:
        """Of the grasp yaws ``yaw + n * step`` (the object's symmetries), the one whose finger
        pads land farthest from other bodies."""
        pos, _ = env.body_pose(name)
        others = [
            (env.body_pose(o.name)[0][:2], o.radius) for o in self.task.scene.objects if o.name != name
        ] + [(env.body_pose(f.name)[0][:2], f.radius) for f in self.task.scene.fixtures if f.movable]
        reach = FINGER_OPEN + FINGER_PAD_HALF[1]
        best, best_score = yaw, -np.inf
        for c in yaw + np.arange(0.0, np.pi, step):
            c = env.ee_yaw + _wrap(c - env.ee_yaw, np.pi)  # the same grasp, turned the short way
            side = np.array([-np.sin(c), np.cos(c)]) * reach
            score = min(
                (np.linalg.norm(pos[:2] + sgn * side - xy) - r for xy, r in others for sgn in (-1, 1)),
                default=np.inf,
            )
            score -= 0.01 * abs(c - env.ee_yaw)  # among equals prefer the smaller turn
            if score > best_score:
                best, best_score = c, score
        return float(best)

    def _holding(self, env, name: str) -> bool:
        pos, _ = env.body_pose(name)
        return (
            env.touching_fingers(name) == 2
            and np.linalg.norm(pos - env.ee_pos) < 0.035
            and env.finger_pos.min() > 0.004
        )

    def act(self, obs, env) -> np.ndarray:
        if self.goal.kind == "press":
            return self._press(env)
        if self.goal.kind == "zone":
            return self._push(env)
        return self._pick_place(env)

    # ------------------------------------------------------------------ pick and place
    def _place_target(self, env) -> tuple[np.ndarray, float]:
        """Grasp-point xy and z at which to let go."""
        obj = _object(self.task, self.goal.obj)
        if self.goal.kind == "stack":
            below = _object(self.task, self.goal.target)
            bpos, _ = env.body_pose(below.name)
            xy = bpos[:2] + 0.002 * self.place_offset
            return xy, bpos[2] + below.half_height + obj.half_height + 0.008
        fx = _fixture(self.task, self.goal.target)
        fpos, _ = env.body_pose(fx.name)
        if self.goal.kind == "in":
            xy = fpos[:2] + 0.02 * self.place_offset
            return xy, fpos[2] + BASKET_FLOOR + obj.half_height + 0.025
        xy = fpos[:2] + 0.015 * self.place_offset
        return xy, fpos[2] + fx.top + obj.half_height + 0.008

    def _pick_place(self, env) -> np.ndarray:
        obj = _object(self.task, self.goal.obj)
        pos, yaw = env.body_pose(obj.name)
        ee = env.ee_pos
        if self.phase == "approach" and self.grasp_yaw is None:
            # a square box can be grasped across either pair of faces, a cylinder from any side
            step = np.pi / 2 if obj.shape == "box" else np.pi / 6
            self.grasp_yaw = self._grasp_yaw(env, obj.name, yaw, step)
        grasp_yaw_err = 0.0 if self.grasp_yaw is None else _wrap(self.grasp_yaw - env.ee_yaw, 2 * np.pi)
        # grasp at the centre, but high enough that the palm clears the top of a tall object
        # and low enough that the finger tips stay just above the object's base (table, plate, crate)
        grasp_z = max(
            pos[2] + obj.half_height + 0.008 - PAD_HALF_Z, pos[2] - obj.half_height + PAD_HALF_Z + 0.004
        )
        held_phases = ("lift", "transport", "lower")
        if self.phase in held_phases and not self._holding(env, obj.name):
            self.phase, self.retries = "regrasp", self.retries + 1
        if self.phase == "regrasp":  # back up above the object with open fingers, then start over
            target = np.array([ee[0], ee[1], max(ee[2], grasp_z + 0.06)])
            if ee[2] >= grasp_z + 0.05:
                self.phase, self.grasp_yaw = "approach", None
            return self._move(env, target, gripper=-1.0)
        if self.phase == "approach":
            xy = pos[:2] + self.grasp_offset
            target = np.array([xy[0], xy[1], max(self.hover, grasp_z + 0.05)])
            if np.linalg.norm(ee[:2] - xy) < 0.008 and abs(grasp_yaw_err) < 0.06:
                self.phase, self.stall, self.last_z = "descend", 0, ee[2]
            return self._move(env, target, grasp_yaw_err, gripper=-1.0)
        if self.phase == "descend":
            xy = pos[:2] + self.grasp_offset
            target = np.array([xy[0], xy[1], grasp_z])
            self.stall = self.stall + 1 if ee[2] > self.last_z - 0.001 else 0
            self.last_z = min(self.last_z, ee[2])
            if abs(ee[2] - grasp_z) < 0.006 and np.linalg.norm(ee[:2] - xy) < 0.01:
                self.phase, self.timer = "close", 0
            elif np.linalg.norm(ee[:2] - xy) > 0.02:
                self.phase = "approach"
            elif self.stall >= 6:  # a finger sits on a neighbour: go up, turn a quarter, retry
                self.phase, self.retries = "approach", self.retries + 1
                self.grasp_yaw = env.ee_yaw + (np.pi / 2 if obj.shape == "box" else np.pi / 4)
            return self._move(env, target, grasp_yaw_err, gripper=-1.0, speed=min(self.speed, 0.8))
        if self.phase == "close":
            self.timer += 1
            if self.timer >= self.close_steps:
                self.phase = "lift" if self._holding(env, obj.name) else "regrasp"
            return self._move(env, np.array([ee[0], ee[1], grasp_z]), gripper=1.0)
        xy, release_z = self._place_target(env)
        carry = max(self.hover, release_z + 0.05)
        if self.phase == "lift":
            if ee[2] > carry - 0.02:
                self.phase = "transport"
            return self._move(env, np.array([ee[0], ee[1], carry]), gripper=1.0)
        yaw_err = 0.0
        if self.goal.kind == "stack":  # turn the held cube square to the one below
            _, below_yaw = env.body_pose(self.goal.target)
            yaw_err = _wrap(below_yaw - yaw, np.pi / 2)
        if self.phase == "transport":
            if np.linalg.norm(ee[:2] - xy) < 0.01 and abs(yaw_err) < 0.08:
                self.phase = "lower"
            return self._move(env, np.array([xy[0], xy[1], carry]), yaw_err, gripper=1.0)
        if self.phase == "lower":
            if ee[2] < release_z + 0.005:
                self.phase, self.timer = "release", 0
            return self._move(env, np.array([xy[0], xy[1], release_z]), yaw_err, gripper=1.0, speed=0.6)
        if self.phase == "release":
            self.timer += 1
            if self.timer >= 8:  # fully open before moving away
                self.phase = "retreat"
            return self._move(env, ee, gripper=-1.0)
        # retreat: up and away; if the object did not end up at the goal, try again
        if ee[2] > release_z + 0.04 and not env.success():
            self.phase, self.grasp_yaw = "approach", None
        return self._move(env, np.array([ee[0], ee[1], carry]), gripper=-1.0)

    # ------------------------------------------------------------------ push
    def _free_push_start(self, env, name: str, pos, direction, contact: float) -> tuple[float, float]:
        """(angle off the object-to-goal line, gap behind the object) of a push start where both
        finger pads land clear of other bodies: straight behind if free, else up to 0.9 rad to
        either side (the push then curves onto the line), else closer to the object."""
        others = [o for o in self.task.scene.objects if o.name != name]
        others += [f for f in self.task.scene.fixtures if f.kind != "zone"]
        centres = {o.name: env.body_pose(o.name)[0][:2] for o in others}
        spread = FINGER_OPEN * (1 - PUSH_GRIPPER) / 2 + FINGER_PAD_HALF[1]
        best, best_clear = (0.0, 0.03), -np.inf
        starts = [(a, g) for g in (0.03, 0.008) for a in (0.0, 0.3, -0.3, 0.6, -0.6, 0.9, -0.9)]
        for angle, gap in [s for s in starts if s not in self.blocked_starts] or starts[:1]:
            d = _rotate(direction, angle)
            normal = np.array([-d[1], d[0]])
            pads = [pos - d * (contact + gap) + sgn * spread * normal for sgn in (-1, 1)]
            clear = min((_distance_to(o, centres[o.name], p) for o in others for p in pads), default=np.inf)
            if clear > 0.025:
                return angle, gap
            if clear > best_clear:
                best, best_clear = (angle, gap), clear
        return best

    def _push(self, env) -> np.ndarray:
        obj = _object(self.task, self.goal.obj)
        pos, _ = env.body_pose(obj.name)
        ee = env.ee_pos
        centre = np.array(self.task.scene.fixed_positions[self.goal.target])
        to_goal = centre - pos[:2]
        dist = float(np.linalg.norm(to_goal))
        direction = to_goal / max(dist, 1e-6)
        # closed fingers turned across the push direction: the pusher face is both pads side by side
        yaw_err = _wrap(np.arctan2(direction[1], direction[0]) - env.ee_yaw, np.pi)
        contact = FINGER_PAD_HALF[0] + obj.radius + 0.004
        push_z = PUSH_Z
        if self.phase == "approach" and self.push_start is None:
            self.push_start = self._free_push_start(env, obj.name, pos[:2], direction, contact)
        angle, gap = (0.0, 0.03) if self.push_start is None else self.push_start
        start_dir = _rotate(direction, angle)
        behind = pos[:2] - start_dir * (contact + gap)
        offset = ee[:2] - pos[:2]
        lateral = float(direction[0] * offset[1] - direction[1] * offset[0])  # signed distance off the line
        if self.phase == "approach":
            if np.linalg.norm(ee[:2] - behind) < 0.01 and abs(yaw_err) < 0.06:
                self.phase, self.stall, self.last_z = "lower", 0, ee[2]
            return self._move(env, [behind[0], behind[1], self.hover], yaw_err, gripper=PUSH_GRIPPER)
        if self.phase == "lower":
            self.stall = self.stall + 1 if ee[2] > self.last_z - 0.001 else 0
            self.last_z = min(self.last_z, ee[2])
            if ee[2] < push_z + 0.006:
                self.phase = "push"
            elif np.linalg.norm(ee[:2] - behind) > 0.02:
                self.phase = "approach"
            elif self.stall >= 6:  # a finger sits on something: start from another side
                self.blocked_starts.add(self.push_start)
                self.phase, self.retries = "lift", self.retries + 1
            return self._move(env, [behind[0], behind[1], push_z], yaw_err, gripper=PUSH_GRIPPER)
        if self.phase == "push":
            if dist < 0.01:
                self.phase = "retreat"
            elif (
                abs(lateral) > 0.03 + abs(np.sin(angle)) * (contact + gap)
                or np.linalg.norm(ee[:2] - pos[:2]) > contact + 0.05
            ):
                self.phase, self.retries = "lift", self.retries + 1
            # walk forward along the object-to-goal line (slower near the goal) while steering
            # back onto that line; the arm set-point leads the blocked fingers, which pushes
            normal = np.array([-direction[1], direction[0]])
            step = min(0.012, 0.5 * dist + 0.002)
            target = ee[:2] + direction * step - normal * lateral * 0.5
            return self._move(env, [target[0], target[1], push_z], yaw_err, gripper=PUSH_GRIPPER, speed=0.6)
        if self.phase == "lift":
            if ee[2] > push_z + 0.05:
                self.phase, self.push_start = "approach", None
            return self._move(env, [ee[0], ee[1], push_z + 0.07], gripper=PUSH_GRIPPER)
        # retreat straight back from the object, then up; push again if it is not there yet
        back = pos[:2] - direction * (contact + 0.04)
        if not env.success() and np.linalg.norm(ee[:2] - back) < 0.01:
            self.phase, self.push_start = "approach", None
        return self._move(env, [back[0], back[1], push_z + 0.03], gripper=PUSH_GRIPPER)

    # ------------------------------------------------------------------ press
    def _press(self, env) -> np.ndarray:
        bpos, _ = env.body_pose("button")
        ee = env.ee_pos
        xy = bpos[:2] + self.grasp_offset
        if self.phase == "approach":
            if np.linalg.norm(ee[:2] - xy) < 0.008:
                self.phase = "press"
            return self._move(env, [xy[0], xy[1], self.hover], gripper=1.0)
        # the cap top sits 2.4 cm above its body origin; push the closed finger tips 1.5 cm into it
        press_z = bpos[2] + 0.024 - 0.015 + PAD_HALF_Z
        if env.data.qpos[env.model.joint("button_joint").qposadr[0]] < BUTTON_PRESSED:
            press_z = ee[2]
        return self._move(env, [xy[0], xy[1], press_z], gripper=1.0, speed=0.6)
