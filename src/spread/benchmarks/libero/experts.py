"""Scripted experts for LIBERO tasks, reading object poses from the simulator (privileged).

The task's goal comes from its BDDL file (LIBERO's own parser). Supported goals:

* ``(In obj region)`` / ``(On obj target)``: pick and place: above the object, descend, close,
  lift, carry the object (closed loop on its measured position) over the target, lower, open.
  Flat boxes are grasped across their short side (gripper yaw aligned); bowls, ramekins and
  plates by the rim, at the rim point with most room for the hand. A grasp that did not lift the
  object is retried (off-centre, the next-best rim point).
* ``(On plate region)``: push the plate across the table (its rim is too low to pinch).
* ``(In obj region)`` with the region in a closed drawer: set the object aside if it is in the
  drawer's way, open the drawer, then pick and place (``ChainedExpert``).
* ``(Open region)`` of a sliding drawer: grasp the handle from the front (gripper horizontal,
  fingers closing vertically across the handle bar) and pull along the drawer's slide axis.
* ``(Turnon obj)`` of a knob (the stove): grasp the knob's bar over its hinge, fingers across the
  bar, and turn the wrist about the hinge axis.

Not supported (``UnsupportedTask``): ``Close``, ``Turnoff``, hinged doors (microwave) and
multi-predicate goals.

Translation commands are ``clip(10 (target - eef), -1, 1)`` in OSC_POSE's delta units; rotation
commands drive the gripper to the wanted orientation (pointing down with a yaw, or the drawer
expert's horizontal grasp).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spread.benchmarks.libero.geometry import (
    Box,
    bearing,
    collision_geoms,
    geom_corners,
    gripper_frame,
    object_box,
    wrap_half_turn,
    xy_distance,
)

OPEN, CLOSE = -1.0, 1.0
POSITION_GAIN = 10.0
ROTATION_GAIN = 2.0
# Gaussian hand jitter on the six motion commands, its scale drawn per episode from this range (as
# the tabletop experts do). Without it the rotation commands barely move (std 0.004-0.023 on
# LIBERO-OBJECT task 0 against 0.2-0.6 for translation): the GMM's scales there shrink towards
# their 1e-4 floor and their 1/sigma^2 gradients swamp the rest (docs/libero.md).
HAND_JITTER = (0.03, 0.1)
RIM_GRASPED = ("bowl", "ramekin", "plate")  # concave: pinch the rim, not the middle
PUSHED = ("plate",)  # flat and wide: its rim is too low to pinch reliably; slide it


class UnsupportedTask(ValueError):
    """The scripted expert cannot solve this task's goal."""


def parse_goal(bddl_file) -> list[list[str]]:
    """The goal predicates of a BDDL file, e.g. [["in", "alphabet_soup_1", "basket_1_contain_region"]]."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    return robosuite_parse_problem(str(bddl_file))["goal_state"]


def make_expert(bddl_file):
    goal = parse_goal(bddl_file)
    if len(goal) != 1:
        raise UnsupportedTask(f"{bddl_file}: the scripted expert solves single-predicate goals; got {goal}")
    predicate = [word.lower() for word in goal[0]]
    if predicate[0] == "on" and len(predicate) == 3 and any(word in predicate[1] for word in PUSHED):
        return PushExpert(predicate[1], predicate[2])
    if predicate[0] in ("in", "on") and len(predicate) == 3:
        place = PickPlaceExpert(predicate[1], predicate[2], predicate[0])
        if predicate[0] == "in":  # e.g. "open the top drawer and put the bowl inside"
            return ChainedExpert(
                SetAsideExpert(predicate[1], predicate[2]),
                OpenDrawerExpert(predicate[2], only_if_closed=True),
                place,
            )
        return place
    if predicate[0] == "open" and len(predicate) == 2:
        return OpenDrawerExpert(predicate[1])
    if predicate[0] == "turnon" and len(predicate) == 2:
        return TurnOnExpert(predicate[1])
    raise UnsupportedTask(f"{bddl_file}: no scripted expert for goal {goal[0]}")


class _Arm:
    """Reads the gripper's pose and turns target poses into OSC_POSE actions."""

    def __init__(self, env, rng: np.random.Generator | None = None):
        self.sim = env.sim
        # the episode's jitter, from its generator (a demo reruns exactly); none without one
        self.rng = rng
        self.jitter = float(rng.uniform(*HAND_JITTER)) if rng is not None else 0.0
        robot = env.robosuite_env.robots[0]
        self.eef_site = robot.eef_site_id
        model = self.sim.model
        self.fingers = (model.body_name2id("gripper0_leftfinger"), model.body_name2id("gripper0_rightfinger"))
        self.base = model.body_name2id(robot.robot_model.root_body)
        self.wrist = model.joint_name2id(robot.robot_model.joints[-1])  # turns the hand about its axis
        self.wrist_range = np.array(model.jnt_range[self.wrist])

    @property
    def position(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.eef_site])

    @property
    def rotation(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.eef_site]).reshape(3, 3)

    @property
    def finger_yaw(self) -> float:
        """Yaw of the line the fingers close along (the gripper frame's x axis)."""
        axis = self.rotation[:, 0]
        return float(np.arctan2(axis[1], axis[0]))

    WRIST_MARGIN = 0.4  # rad kept from the wrist joint's limits

    def yaw_for(self, yaw: float, *targets_xy: np.ndarray) -> float:
        """Of the finger yaws equivalent to ``yaw`` (a half turn apart), the one nearest the current
        that leaves the wrist joint clear of its limits over every one of ``targets_xy``.

        Holding a world yaw while the arm swings towards a target turns the wrist by the swing;
        near a limit the wrist stops and the controller drags the hand away from its target.
        """
        data = self.sim.data
        near = self.finger_yaw + wrap_half_turn(yaw - self.finger_yaw)
        base = data.body_xpos[self.base][:2]
        here = bearing(self.position[:2] - base)
        swings = [(bearing(np.asarray(xy) - base) - here + np.pi) % (2 * np.pi) - np.pi for xy in targets_xy]
        axis_z = data.xaxis[self.wrist][2]  # about -z when the hand points down
        wrist = data.qpos[self.sim.model.jnt_qposadr[self.wrist]]
        low, high = self.wrist_range + [self.WRIST_MARGIN, -self.WRIST_MARGIN]
        for candidate in sorted((near, near - np.pi, near + np.pi), key=lambda c: abs(c - self.finger_yaw)):
            predicted = [wrist + (candidate - self.finger_yaw - swing) / axis_z for swing in swings]
            if low <= min(predicted) and max(predicted) <= high:
                return candidate
        return near

    def reachable_frame(self, *frames: np.ndarray) -> np.ndarray:
        """The first of equivalent gripper frames (e.g. the same grasp a half turn about the
        approach axis) that leaves the wrist joint clear of its limits, else the one nearest the
        middle of its range; the wrist's turn is the rotation's component along its axis."""
        data = self.sim.data
        wrist = data.qpos[self.sim.model.jnt_qposadr[self.wrist]]
        axis = data.xaxis[self.wrist]
        low, high = self.wrist_range + [self.WRIST_MARGIN, -self.WRIST_MARGIN]
        after = [wrist + Rotation.from_matrix(frame @ self.rotation.T).as_rotvec() @ axis for frame in frames]
        for frame, value in zip(frames, after):
            if low <= value <= high:
                return frame
        return frames[int(np.argmin([abs(value - self.wrist_range.mean()) for value in after]))]

    def action(self, target: np.ndarray, yaw: float, gripper: float) -> np.ndarray:
        """Move to ``target`` pointing straight down, the fingers closing along ``yaw``."""
        finger_line = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        return self.pose_action(target, gripper_frame(finger_line, np.array([0.0, 0.0, -1.0])), gripper)

    def pose_action(self, target: np.ndarray, wanted: np.ndarray, gripper: float) -> np.ndarray:
        """Move to ``target`` with the gripper frame ``wanted`` (3 x 3, columns x, y, z)."""
        translation = np.clip(POSITION_GAIN * (target - self.position), -1.0, 1.0)
        error = Rotation.from_matrix(wanted @ self.rotation.T).as_rotvec()
        rotation = np.clip(ROTATION_GAIN * error, -1.0, 1.0)
        if self.jitter:
            motion = np.concatenate([translation, rotation]) + self.rng.normal(0.0, self.jitter, 6)
            translation, rotation = np.split(np.clip(motion, -1.0, 1.0), 2)
        return np.concatenate([translation, rotation, [gripper]])


class PickPlaceExpert:
    """Pick ``obj`` and put it in / on ``target`` (an object or a region site)."""

    APPROACH_HEIGHT = 0.10  # above the grasp point before descending
    CLOSE_STEPS = 12
    RELEASE_STEPS = 10
    CLEARANCE = 0.03  # object bottom above the target's top when released
    MAX_RETRIES = 2
    LIFT = 0.12  # at least this high above the grasp before carrying: clears drawer and box walls
    CARRY_MARGIN = 0.08  # object bottom above the target's top while carried
    RETREAT_RISE = 0.05  # how far up each retreating step aims
    # when a phase is done (metres, radians) ...
    ABOVE_GRASP = 0.015  # the hand is over the grasp point
    YAW_ALIGNED = 0.08  # the fingers are on the grasp line
    AT_GRASP = 0.008  # the fingertips are at the grasp point
    AT_CARRY_HEIGHT = 0.02
    OVER_TARGET = 0.01  # the object's centre is over the target
    AT_RELEASE_HEIGHT = 0.01
    LIFTED = 0.03  # the object rose this much: the grasp held
    # ... or, at the latest, after this many steps in it
    TIMEOUT = {"approach": 80, "descend": 40, "lift": 60, "carry": 120, "lower": 60}
    # the grasp
    ELONGATED = 1.25  # major / minor extent from which the fingers close across the short side
    RETRY_SHIFT = 0.02  # a retried grasp moves this far along the long side
    GRASP_BELOW_TOP = 0.04  # fingertips at most this far below the top (and no lower than half-way)
    RIM_BELOW_TOP = 0.015  # a rim grasp pinches this far below the rim
    RIM_INSET = 0.012  # from the rim's outer edge inwards
    RIM_POINTS = 12  # candidate rim points, evenly around
    HAND_REACH = 0.10  # the hand spans this far outwards from a rim grasp, along the finger line
    ENOUGH_ROOM = 0.06  # beyond this clearance from obstacles every rim point ranks alike
    OBSTACLE_BAND = (0.02, 0.12)  # an object reaching this far below / above the grasp is in the way

    def __init__(self, obj: str, target: str, relation: str):
        self.obj, self.target, self.relation = obj, target, relation
        self.is_bowl = any(word in obj for word in RIM_GRASPED)

    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        self.rng = rng if rng is not None else np.random.default_rng()
        self.arm = _Arm(env, self.rng)
        robosuite_env = env.robosuite_env
        if self.obj not in robosuite_env.obj_body_id:
            raise UnsupportedTask(f"object {self.obj!r} not in this scene")
        self.phase, self.phase_steps = "approach", 0
        self.retries = 0
        self._env = env
        self._rim_candidates = None
        self._yaw_attempt = None
        self.grasp_offset = None  # eef - object centre, frozen at the grasp
        self.yaw = self.start_yaw = self.arm.finger_yaw
        self.carry_z = None

    # ---------------------------------------------------------------- scene queries
    def _object_box(self, env) -> Box:
        return object_box(env.sim, env.robosuite_env.obj_body_id[self.obj])

    def _target_point_and_top(self, env) -> tuple[np.ndarray, float]:
        """Where the object's centre should end up (x, y) and the height it must clear."""
        robosuite_env = env.robosuite_env
        state = robosuite_env.object_states_dict[self.target]
        point = np.array(state.get_geom_state()["pos"])
        owner = getattr(state, "parent_name", None) if state.object_state_type == "site" else self.target
        if owner is not None and owner in robosuite_env.obj_body_id:
            top = object_box(env.sim, robosuite_env.obj_body_id[owner]).high[2]
        else:
            top = point[2]
        if state.object_state_type != "site":
            point = object_box(env.sim, robosuite_env.obj_body_id[self.target]).center
        return point, float(top)

    def _grasp(self, box: Box) -> tuple[np.ndarray, float]:
        """Grasp point and finger yaw for the object's current box."""
        height = box.high[2] - box.low[2]
        if self.is_bowl:
            return self._rim_grasp(box)
        z = max(box.low[2] + 0.5 * height, box.high[2] - self.GRASP_BELOW_TOP)
        centre = box.center[:2]
        if box.elongation > self.ELONGATED and self.retries:
            # a retry grasps off-centre along the long side: the hand may have hit a neighbour
            major = box.minor_axis_yaw + np.pi / 2
            side = 1.0 if self.retries == 1 else -1.0
            centre = centre + side * self.RETRY_SHIFT * np.array([np.cos(major), np.sin(major)])
        yaw = box.minor_axis_yaw if box.elongation > self.ELONGATED else self.arm.finger_yaw
        return np.array([centre[0], centre[1], z]), self._finger_yaw(yaw, centre)

    def _rim_grasp(self, box: Box) -> tuple[np.ndarray, float]:
        """Pinch the rim where the hand has most room: the hand spans ~10 cm outwards along the
        finger line, so rank rim points by the distance of that segment from every other object
        that rises above the grasp height (drawers, boxes, cabinets); retries take the next one."""
        radius = (box.high[0] - box.low[0] + box.high[1] - box.low[1]) / 4
        z = box.high[2] - self.RIM_BELOW_TOP
        if self._rim_candidates is None:
            self._held_centre = box.center[:2]
            scored = []
            for angle in np.linspace(-np.pi, np.pi, self.RIM_POINTS, endpoint=False):
                direction = np.array([np.cos(angle), np.sin(angle)])
                point = box.center[:2] + (radius - self.RIM_INSET) * direction
                hand = point + np.linspace(0.0, self.HAND_REACH, 6)[:, None] * direction
                clearance = min((xy_distance(hand, other) for other in self._obstacles(z)), default=1.0)
                turn = abs(wrap_half_turn(angle - self.start_yaw))
                # most room first (beyond ENOUGH_ROOM all is room); then the side facing the robot (-x)
                room = min(clearance, self.ENOUGH_ROOM)
                scored.append((-round(room, 2), round(direction[0], 1), turn, angle))
            self._rim_candidates = [angle for *_, angle in sorted(scored)]
        angle = self._rim_candidates[min(self.retries, len(self._rim_candidates) - 1)]
        point = box.center[:2] + (radius - self.RIM_INSET) * np.array([np.cos(angle), np.sin(angle)])
        return np.array([point[0], point[1], z]), self._finger_yaw(angle, point)

    def _finger_yaw(self, line_yaw: float, target_xy: np.ndarray) -> float:
        """The yaw that puts the fingers on ``line_yaw``: chosen once per grasp attempt (the
        equivalent the wrist can reach), then following the line's small changes."""
        if self.arm.rotation[2, 2] > -0.9:
            # not pointing down yet (e.g. after opening a drawer): the wrist prediction needs
            # the hand's axis vertical, so choose later
            return self.arm.finger_yaw + wrap_half_turn(line_yaw - self.arm.finger_yaw)
        if self._yaw_attempt != self.retries:
            place_xy = self._target_point_and_top(self._env)[0][:2]
            self._yaw_attempt, self._attempt_yaw = (
                self.retries,
                self.arm.yaw_for(line_yaw, target_xy, place_xy),
            )
        return self._attempt_yaw + wrap_half_turn(line_yaw - self._attempt_yaw)

    def _obstacles(self, grasp_z: float) -> list[Box]:
        robosuite_env = self._env.robosuite_env
        boxes = []
        for name, body in robosuite_env.obj_body_id.items():
            if name == self.obj:
                continue
            other = object_box(self._env.sim, body)
            # furniture holding the object (a drawer's cabinet) encloses it: its box says nothing
            # about where its walls are, so it is not an obstacle here
            holds = np.all(other.low[:2] <= self._held_centre) and np.all(self._held_centre <= other.high[:2])
            below, above = self.OBSTACLE_BAND
            if not holds and other.high[2] > grasp_z - below and other.low[2] < grasp_z + above:
                boxes.append(other)
        return boxes

    # ---------------------------------------------------------------- policy
    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _timed_out(self) -> bool:
        return self.phase_steps > self.TIMEOUT[self.phase]

    def act(self, obs, env) -> np.ndarray:
        self.phase_steps += 1
        arm = self.arm
        eef = arm.position
        box = self._object_box(env)
        if self.phase in ("approach", "descend"):
            grasp, self.yaw = self._grasp(box)
            if self.phase == "approach":
                above = grasp + [0.0, 0.0, self.APPROACH_HEIGHT]
                yaw_error = abs(wrap_half_turn(self.yaw - arm.finger_yaw))
                over = np.linalg.norm(above - eef) < self.ABOVE_GRASP and yaw_error < self.YAW_ALIGNED
                if over or self._timed_out():
                    self._next("descend")
                return arm.action(above, self.yaw, OPEN)
            if np.linalg.norm(grasp - eef) < self.AT_GRASP or self._timed_out():
                self._next("close")
            return arm.action(grasp, self.yaw, OPEN)
        if self.phase == "close":
            if self.grasp_offset is None or self.phase_steps == 1:
                self.grasp_offset = eef - box.center
                self.grasped_low = box.low[2]
                self.hold = eef.copy()
            if self.phase_steps >= self.CLOSE_STEPS:
                target_point, target_top = self._target_point_and_top(env)
                object_below_eef = eef[2] - box.low[2]
                self.carry_z = max(eef[2] + self.LIFT, target_top + object_below_eef + self.CARRY_MARGIN)
                self._next("lift")
            return arm.action(self.hold, self.yaw, CLOSE)
        target_point, target_top = self._target_point_and_top(env)
        object_below_eef = eef[2] - box.low[2]
        if self.phase == "lift":
            goal = np.array([eef[0], eef[1], self.carry_z])
            if abs(self.carry_z - eef[2]) < self.AT_CARRY_HEIGHT or self._timed_out():
                lifted = box.low[2] - self.grasped_low > self.LIFTED
                if not lifted:
                    # the grasp missed (the object stayed down): open and try again from above
                    self.retries += 1
                    self.grasp_offset = None
                    self._next("approach" if self.retries <= self.MAX_RETRIES else "give_up")
                    return arm.action(eef, self.yaw, OPEN)
                self._next("carry")
            return arm.action(goal, self.yaw, CLOSE)
        if self.phase == "carry":
            shift = target_point[:2] - box.center[:2]
            goal = np.array([eef[0] + shift[0], eef[1] + shift[1], self.carry_z])
            if np.linalg.norm(shift) < self.OVER_TARGET or self._timed_out():
                self._next("lower")
            return arm.action(goal, self.yaw, CLOSE)
        if self.phase == "lower":
            shift = target_point[:2] - box.center[:2]
            release_z = target_top + self.CLEARANCE + object_below_eef
            goal = np.array([eef[0] + shift[0], eef[1] + shift[1], release_z])
            if abs(release_z - eef[2]) < self.AT_RELEASE_HEIGHT or self._timed_out():
                self._next("release")
            return arm.action(goal, self.yaw, CLOSE)
        if self.phase == "release":
            if self.phase_steps >= self.RELEASE_STEPS:
                self._next("retreat")
            return arm.action(eef, self.yaw, OPEN)
        if self.phase == "give_up":
            return arm.action(eef, self.yaw, OPEN)
        # retreat: move up and wait for the object to settle
        return arm.action(eef + [0.0, 0.0, self.RETREAT_RISE], self.yaw, OPEN)


# ------------------------------------------------------------------------------------ articulated
def _articulation_sign(obj, on_key: str, off_key: str) -> float:
    """+1 if the joint value grows from the `off` range to the `on` range (e.g. open, turned on)."""
    ranges = obj.object_properties["articulation"]
    return 1.0 if np.mean(ranges[on_key]) > np.mean(ranges[off_key]) else -1.0


class _JointExpert:
    """Shared parts of the experts that move one joint of a fixture (a drawer, a knob)."""

    CLOSE_STEPS = 12
    STALL_STEPS = 15  # this long without the joint moving: the grasp slipped, grasp again
    MOVED = 0.01  # joint travel (m or rad) that counts as moving
    MAX_RETRIES = 2
    TIMEOUT: dict[str, int] = {}  # steps in a phase before moving on anyway

    def _timed_out(self) -> bool:
        return self.phase_steps > self.TIMEOUT[self.phase]

    def _bind(self, env, joint: str, rng: np.random.Generator | None) -> None:
        model = env.sim.model._model
        self.arm = _Arm(env, rng if rng is not None else np.random.default_rng())
        self._data = env.sim.data._data
        self.joint = model.joint(joint).id
        self.qpos_address = model.jnt_qposadr[self.joint]
        self.body = model.jnt_bodyid[self.joint]
        self.geoms = collision_geoms(model, self.body)
        self._model = model
        self.home = self.arm.position.copy()
        self.phase, self.phase_steps, self.retries = "approach", 0, 0

    @property
    def joint_value(self) -> float:
        return float(self._data.qpos[self.qpos_address])

    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0
        if phase == "move":
            self.move_start = self.joint_value

    def _stalled(self) -> bool:
        """True (and the next grasp is queued) when the joint has not moved since the grasp."""
        if self.phase_steps < self.STALL_STEPS or abs(self.joint_value - self.move_start) > self.MOVED:
            return False
        self.retries += 1
        self._next("approach" if self.retries <= self.MAX_RETRIES else "give_up")
        return True


class OpenDrawerExpert(_JointExpert):
    """Open the sliding drawer that holds ``region`` (e.g. ``wooden_cabinet_1_middle_region``).

    The gripper comes level with the handle from the front, pointing into the cabinet with the
    fingers closing vertically across the handle bar, closes, and pulls along the slide axis.
    (From above, the handle of the drawer over it and the cabinet's front are in the hand's way.)
    """

    STANDOFF = 0.08  # in front of the handle before moving in
    RELEASE_STEPS = 8
    PULL_STEP = 0.05  # each pulling step aims this far out along the slide
    BACK_OFF = (0.15, 0.10)  # after letting go: out along the slide, then up
    IN_FRONT, AT_HANDLE, BACKED_OFF, HOME = 0.01, 0.006, 0.02, 0.03  # a phase's target reached
    POINTING_DOWN = -0.95  # the gripper's z axis has this vertical component or less
    TIMEOUT = {"approach": 120, "reach": 40, "let_go": RELEASE_STEPS + 60, "retract": 80, "point_down": 60}

    def __init__(self, region: str, only_if_closed: bool = False):
        """``only_if_closed``: a first step before placing something in ``region``, done at once
        when the region is not in a drawer or its drawer is open already."""
        self.region, self.only_if_closed = region, only_if_closed

    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        robosuite_env = env.robosuite_env
        site = robosuite_env.object_sites_dict.get(self.region)
        joints = getattr(site, "joints", None) if site is not None else None
        self._site_state = robosuite_env.object_states_dict.get(self.region)
        if self.only_if_closed and (not joints or self._site_state is None or self._site_state.is_open()):
            self.phase = "done"
            return
        if not joints:
            raise UnsupportedTask(f"{self.region!r} is not a region of an articulated fixture in this scene")
        self._bind(env, joints[0], rng)
        if self._model.jnt_type[self.joint] != 2:  # mjJNT_SLIDE
            raise UnsupportedTask(f"{self.region!r} opens about a hinge; the expert opens sliding drawers")
        owner = robosuite_env.get_object(site.parent_name)
        sign = _articulation_sign(owner, "default_open_ranges", "default_close_ranges")
        self.outwards = sign * self._data.xaxis[self.joint].copy()  # the way the drawer slides open
        # the handle: the drawer's collision geom furthest out along the slide
        anchor = self._data.xanchor[self.joint]
        handle = max(self.geoms, key=lambda g: (self._data.geom_xpos[g] - anchor) @ self.outwards)
        self.handle_geom = handle
        self.frame = gripper_frame(np.array([0.0, 0.0, 1.0]), -self.outwards)

    def act(self, obs, env) -> np.ndarray:
        self.phase_steps += 1
        arm, handle = self.arm, self._data.geom_xpos[self.handle_geom].copy()
        if self.phase == "approach" and self.phase_steps == 1:
            # fingers closing up-down or down-up: the same grasp; the first one the wrist can turn to
            vertical = np.array([0.0, 0.0, 1.0])
            self.frame = arm.reachable_frame(
                *(gripper_frame(v, -self.outwards) for v in (vertical, -vertical))
            )
        if self.phase == "approach":
            target = handle + self.STANDOFF * self.outwards
            if np.linalg.norm(target - arm.position) < self.IN_FRONT or self._timed_out():
                self._next("reach")
            return arm.pose_action(target, self.frame, OPEN)
        if self.phase == "reach":
            if np.linalg.norm(handle - arm.position) < self.AT_HANDLE or self._timed_out():
                self._next("close")
            return arm.pose_action(handle, self.frame, OPEN)
        if self.phase == "close":
            if self.phase_steps >= self.CLOSE_STEPS:
                self._next("move")
            return arm.pose_action(arm.position, self.frame, CLOSE)
        if self.phase == "move" and self._site_state.is_open():
            self._next("let_go")
            self.let_go_at = arm.position.copy()
        if self.phase == "move" and not self._stalled():
            return arm.pose_action(arm.position + self.PULL_STEP * self.outwards, self.frame, CLOSE)
        if self.phase == "let_go":
            # open, then back off out and up, clear of the drawer, for whatever comes next
            if self.phase_steps > self.RELEASE_STEPS:
                out, up = self.BACK_OFF
                target = self.let_go_at + out * self.outwards + [0.0, 0.0, up]
                if np.linalg.norm(target - arm.position) < self.BACKED_OFF or self._timed_out():
                    self._next("retract")
                return arm.pose_action(target, self.frame, OPEN)
            return arm.pose_action(self.let_go_at, self.frame, OPEN)
        if self.phase == "retract":
            # back where the arm started, still level, then point down there: turning the hand
            # near the drawer sweeps the fingers into its front and pushes it shut, and out by
            # the drawer the arm is stretched to its joint limits
            if np.linalg.norm(self.home - arm.position) < self.HOME or self._timed_out():
                self._next("point_down")
            return arm.pose_action(self.home, self.frame, OPEN)
        if self.phase == "point_down":
            down = gripper_frame(
                np.array([-self.outwards[1], self.outwards[0], 0.0]), np.array([0.0, 0.0, -1.0])
            )
            if arm.rotation[2, 2] < self.POINTING_DOWN or self._timed_out():
                self._next("done")
            return arm.pose_action(self.home, down, OPEN)
        return arm.pose_action(arm.position, self.frame, OPEN)  # give up, done, or let go to grasp again

    def done(self, env) -> bool:
        return self.phase == "done"


class TurnOnExpert(_JointExpert):
    """Turn on ``obj`` by its knob (LIBERO's stove): grasp the knob's bar over its hinge, the
    fingers across the bar, and turn the wrist about the hinge by ``TURN`` radians."""

    TURN = 1.0  # LIBERO's stove counts as on from 0.5 rad
    TURN_RATE = 0.04  # rad per step
    GRASP_DEPTH = 0.012  # fingertips this far below the top of the bar
    BAR_RISE = 0.03  # the bar's geoms rise this far above the hinge's anchor (the dial's do not)
    APPROACH_HEIGHT = 0.08
    RETREAT_RISE = 0.03
    ABOVE_GRASP, YAW_ALIGNED, AT_GRASP = 0.01, 0.05, 0.006  # a phase's target reached
    TIMEOUT = {"approach": 80, "descend": 40}

    def __init__(self, obj: str):
        self.obj = obj

    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        robosuite_env = env.robosuite_env
        try:
            owner = robosuite_env.get_object(self.obj)
        except KeyError:
            owner = None
        hinges = [
            j for j in getattr(owner, "joints", []) if env.sim.model._model.joint(j).type[0] == 3
        ]  # mjJNT_HINGE
        if owner is None or not hinges:
            raise UnsupportedTask(f"{self.obj!r} has no knob (hinge joint) in this scene")
        self._bind(env, hinges[0], rng)
        data, axis = self._data, self._data.xaxis[self.joint]
        if abs(axis[2]) < 0.9:
            raise UnsupportedTask(f"{self.obj!r}: the expert turns knobs on a vertical hinge")
        # joint value up = counter-clockwise about the hinge axis
        sign = _articulation_sign(owner, "default_turnon_ranges", "default_turnoff_ranges")
        self.turn = sign * np.sign(axis[2]) * self.TURN
        # the bar: the knob's geoms that rise clear of its dial; its long axis from a 2-D PCA
        anchor = data.xanchor[self.joint].copy()
        corners = [geom_corners(self._model, data, g) for g in self.geoms]
        tall = [c for c in corners if c[:, 2].max() > anchor[2] + self.BAR_RISE] or corners
        points = np.concatenate(tall)
        flat = points[:, :2] - points[:, :2].mean(axis=0)
        major = np.linalg.eigh(flat.T @ flat)[1][:, 1]
        across = np.arctan2(major[1], major[0]) + np.pi / 2
        self.start_yaw = self.arm.finger_yaw + wrap_half_turn(across - self.arm.finger_yaw)
        self.grasp = np.array([anchor[0], anchor[1], points[:, 2].max() - self.GRASP_DEPTH])

    def act(self, obs, env) -> np.ndarray:
        self.phase_steps += 1
        arm = self.arm
        if self.phase == "approach":
            above = self.grasp + [0.0, 0.0, self.APPROACH_HEIGHT]
            aligned = abs(wrap_half_turn(self.start_yaw - arm.finger_yaw)) < self.YAW_ALIGNED
            if (np.linalg.norm(above - arm.position) < self.ABOVE_GRASP and aligned) or self._timed_out():
                self._next("descend")
            return arm.action(above, self.start_yaw, OPEN)
        if self.phase == "descend":
            if np.linalg.norm(self.grasp - arm.position) < self.AT_GRASP or self._timed_out():
                self._next("close")
            return arm.action(self.grasp, self.start_yaw, OPEN)
        if self.phase == "close":
            if self.phase_steps >= self.CLOSE_STEPS:
                self._next("move")
            return arm.action(self.grasp, self.start_yaw, CLOSE)
        if self.phase == "move" and not self._stalled():
            turned = np.sign(self.turn) * min(abs(self.turn), self.TURN_RATE * self.phase_steps)
            return arm.action(self.grasp, self.start_yaw + turned, CLOSE)
        return arm.action(arm.position + [0.0, 0.0, self.RETREAT_RISE], arm.finger_yaw, OPEN)


class ChainedExpert:
    """Experts run one after another: each hands over once its ``done(env)`` is true."""

    def __init__(self, *experts):
        self.experts = experts

    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        self._rng, self.index = rng, 0
        self.experts[0].reset(env, rng)

    @property
    def current(self):
        return self.experts[self.index]

    def __getattr__(self, name):  # phase, retries, ... of the expert acting now
        if name in ("experts", "index", "_rng"):
            raise AttributeError(name)
        return getattr(self.current, name)

    def act(self, obs, env) -> np.ndarray:
        while self.index < len(self.experts) - 1 and self.current.done(env):
            self.index += 1
            self.current.reset(env, self._rng)
        return self.current.act(obs, env)


class PushExpert:
    """Slide ``obj`` (flat: a plate) across the table onto ``target`` with the closed gripper.

    The fingertips go down just above the table behind the object (on the side away from the
    target), then push towards the target, steering to keep the object's centre on the line to
    it; when the object turned off that line, the hand lifts and sets up behind it again.
    """

    CONTACT_GAP = 0.015  # behind the object's edge before pushing
    HEIGHT = 0.012  # fingertips above the object's bottom
    MAX_SETUPS = 6
    DONE_DISTANCE = 0.01
    APPROACH_HEIGHT = 0.08  # above the push height while moving behind the object
    PUSH_STEP, OVERSHOOT, STEER = 0.04, 0.005, 0.5  # each push step: length, past the goal, correction
    OFF_LINE = 0.025  # the hand left the line through the object's centre: set up again
    LOST_CONTACT = 0.06  # the hand is this far beyond the object's edge: set up again
    LIFT_HEIGHT, LIFTED = 0.08, 0.06  # a new set-up lifts towards LIFT_HEIGHT, until LIFTED above
    RETREAT_RISE = 0.05
    ABOVE_START, AT_START = 0.01, 0.008  # a phase's target reached
    TIMEOUT = {"approach": 80, "descend": 40, "lift": 30}

    def __init__(self, obj: str, target: str):
        self.obj, self.target = obj, target
        self._place = PickPlaceExpert(obj, target, "on")  # for its scene queries

    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        self._place.reset(env, rng)
        self.arm, self._env = self._place.arm, env
        self.phase, self.phase_steps, self.retries = "approach", 0, 0
        self.yaw = self.arm.finger_yaw

    def _geometry(self):
        box = self._place._object_box(self._env)
        target = self._place._target_point_and_top(self._env)[0][:2]
        to_target = target - box.center[:2]
        distance = float(np.linalg.norm(to_target))
        direction = to_target / max(distance, 1e-9)
        return box, direction, distance, box.footprint_radius

    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _timed_out(self) -> bool:
        return self.phase_steps > self.TIMEOUT[self.phase]

    def act(self, obs, env) -> np.ndarray:
        self.phase_steps += 1
        arm, eef = self.arm, self.arm.position
        box, direction, distance, radius = self._geometry()
        z = box.low[2] + self.HEIGHT
        behind = box.center[:2] - (radius + self.CONTACT_GAP) * direction
        if self.phase == "approach" and self.phase_steps == 1:
            # the hand's long side (the finger line) across the push: a broad pusher that does
            # not reach back into whatever stands behind the object
            across = bearing(direction) + np.pi / 2
            self.yaw = arm.yaw_for(across, behind, box.center[:2] + distance * direction)
        if distance < self.DONE_DISTANCE and self.phase == "push":
            self._next("retreat")
        if self.phase == "approach":
            target = np.array([behind[0], behind[1], z + self.APPROACH_HEIGHT])
            if np.linalg.norm(target - eef) < self.ABOVE_START or self._timed_out():
                self._next("descend")
            return arm.action(target, self.yaw, CLOSE)
        if self.phase == "descend":
            target = np.array([behind[0], behind[1], z])
            if np.linalg.norm(target - eef) < self.AT_START or self._timed_out():
                self._next("push")
            return arm.action(target, self.yaw, CLOSE)
        if self.phase == "push":
            offset = eef[:2] - box.center[:2]
            lateral = offset - (offset @ direction) * direction  # off the line through the centre
            if np.linalg.norm(lateral) > self.OFF_LINE or np.linalg.norm(offset) > radius + self.LOST_CONTACT:
                self.retries += 1
                self._next("lift" if self.retries <= self.MAX_SETUPS else "retreat")
                return arm.action(eef, self.yaw, CLOSE)
            step = min(self.PUSH_STEP, distance + self.OVERSHOOT) * direction - self.STEER * lateral
            return arm.action(np.array([eef[0] + step[0], eef[1] + step[1], z]), self.yaw, CLOSE)
        if self.phase == "lift":
            if eef[2] > z + self.LIFTED or self._timed_out():
                self._next("approach")
            return arm.action(eef + [0.0, 0.0, self.LIFT_HEIGHT], self.yaw, CLOSE)
        return arm.action(eef + [0.0, 0.0, self.RETREAT_RISE], self.yaw, CLOSE)  # retreat


class SetAsideExpert(PickPlaceExpert):
    """Before opening a closed drawer to put ``obj`` in it: if ``obj`` stands where the drawer
    and the hand pulling it will be, carry it sideways out of the way (done at once otherwise).
    """

    PULL = 0.17  # how far the drawer comes out, and some
    LATERAL = 0.20  # set down this far to the side of the handle
    DONE_STEPS = 10  # retreating this long ends it

    def __init__(self, obj: str, region: str):
        super().__init__(obj, region, "on")

    def reset(self, env, rng: np.random.Generator | None = None) -> None:
        super().reset(env, rng)
        self.aside = None
        drawer = OpenDrawerExpert(self.target, only_if_closed=True)
        drawer.reset(env, rng)
        if drawer.done(env):  # not a drawer, or open already
            self.phase = "done"
            return
        handle = env.sim.data._data.geom_xpos[drawer.handle_geom][:2].copy()
        outwards = drawer.outwards[:2] / np.linalg.norm(drawer.outwards[:2])
        across = np.array([-outwards[1], outwards[0]])
        box = self._object_box(env)
        offset = box.center[:2] - handle
        radius = box.footprint_radius
        along, side = offset @ outwards, offset @ across
        if along > self.PULL + radius or abs(side) > self.LATERAL:
            self.phase = "done"
            return
        side_sign = 1.0 if side >= 0 else -1.0
        self.aside = handle + max(along, radius) * outwards + side_sign * self.LATERAL * across
        self.table = float(box.low[2])

    def _target_point_and_top(self, env) -> tuple[np.ndarray, float]:
        if self.aside is None:
            return super()._target_point_and_top(env)
        return np.array([self.aside[0], self.aside[1], self.table]), self.table

    def done(self, env) -> bool:
        return self.phase == "done" or (self.phase == "retreat" and self.phase_steps >= self.DONE_STEPS)
