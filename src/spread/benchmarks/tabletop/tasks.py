"""The three suites, 10 tasks each, as declarative specs: objects, placement regions, goal.

After LIBERO's three kinds of knowledge:
- ``tabletop_object``: WHICH object — a named object among distinct ones goes into the basket.
- ``tabletop_spatial``: WHERE — two identical cubes; the one named by its place goes into the basket.
- ``tabletop_goal``: WHAT — one fixed scene, ten different goals (place, stack, push, press).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from spread.benchmarks.tabletop.scene import FixtureSpec, ObjectSpec, Placement, SceneSpec

COLORS = {
    "red": (0.85, 0.12, 0.1, 1),
    "green": (0.1, 0.65, 0.2, 1),
    "blue": (0.12, 0.3, 0.9, 1),
    "yellow": (0.95, 0.85, 0.1, 1),
    "purple": (0.55, 0.2, 0.75, 1),
    "orange": (1.0, 0.5, 0.05, 1),
    "cyan": (0.1, 0.8, 0.85, 1),
    "pink": (1.0, 0.5, 0.75, 1),
    "white": (0.97, 0.97, 0.97, 1),
    "black": (0.08, 0.08, 0.08, 1),
}

CUBE = (0.022, 0.022, 0.022)
BLOCK = (0.018, 0.018, 0.034)  # a tall square block
CYLINDER = (0.021, 0.026)

BASKET = FixtureSpec("basket", "basket", (0.075, 0.075, 0.05), (0.45, 0.3, 0.15, 1))
PLATE = FixtureSpec("plate", "plate", (0.065, 0.012), (0.95, 0.95, 0.97, 1))
CRATE = FixtureSpec("crate", "crate", (0.045, 0.045, 0.03), (0.35, 0.22, 0.12, 1))
BUTTON = FixtureSpec("button", "button", (0.025, 0.02), (0.9, 0.1, 0.1, 1))
ZONE = FixtureSpec("zone", "zone", (0.05, 0.05, 0.0), (0.98, 0.85, 0.1, 1))

GOAL_KINDS = ("in", "on", "stack", "zone", "press")


@dataclass(frozen=True)
class Goal:
    """``kind`` relates ``obj`` to ``target``: in the basket, on the plate, stacked on another
    object, pushed into the zone, or (``press``) the button pushed down."""

    kind: str
    obj: str
    target: str


@dataclass(frozen=True)
class TaskDef:
    name: str
    language: str
    scene: SceneSpec
    placements: dict[str, Placement]  # every object and movable fixture
    goal: Goal
    # bodies the init-state sampler keeps apart by this clearance (metres) beyond their footprints
    clearance: float = 0.02
    # object -> fixture it starts on top of (exempt from the clearance between the two)
    supports: tuple[tuple[str, str], ...] = ()


def _name(language: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", language.lower()).strip("_")


def _obj(color: str, shape: str) -> ObjectSpec:
    size = {"cube": CUBE, "block": BLOCK, "cylinder": CYLINDER}[shape]
    return ObjectSpec(f"{color}_{shape}", "cylinder" if shape == "cylinder" else "box", size, COLORS[color])


# ---------------------------------------------------------------- object suite
_OBJECT_POOL = (
    ("red", "cube"),
    ("green", "cylinder"),
    ("blue", "cube"),
    ("yellow", "cylinder"),
    ("purple", "block"),
    ("orange", "cube"),
    ("cyan", "cylinder"),
    ("pink", "block"),
    ("white", "cube"),
    ("black", "cylinder"),
)


# Like LIBERO's init regions, every body starts in a small region (a few centimetres) around a
# fixed spot: with tens of demonstrations a policy learns the task, not the whole table (with
# objects anywhere on a 26 x 25 cm area, 50 demos gave 0-1 / 10 closed-loop successes).
_SLOT_JITTER = 0.015
_YAW_JITTER = 0.3

# four object spots on the left of the table; the basket on the right
_OBJECT_SLOTS = ((-0.17, -0.07), (-0.17, 0.07), (-0.04, -0.07), (-0.04, 0.07))


def _slot(x: float, y: float, j: float = _SLOT_JITTER, yaw: float = _YAW_JITTER) -> Placement:
    return Placement((x - j, x + j), (y - j, y + j), (-yaw, yaw))


def object_suite() -> list[TaskDef]:
    tasks = []
    n = len(_OBJECT_POOL)
    for k, (color, shape) in enumerate(_OBJECT_POOL):
        # the target plus three fixed distractors per task (like LIBERO-Object's per-task scenes);
        # the target's spot rotates with the task, so no spot means "the one to pick"
        chosen = [_OBJECT_POOL[(k + d) % n] for d in (0, 3, 5, 7)]
        objects = tuple(_obj(c, s) for c, s in chosen)
        placements = {o.name: _slot(*_OBJECT_SLOTS[(j + k) % 4]) for j, o in enumerate(objects)}
        placements["basket"] = _slot(0.155, 0.0, yaw=0.0)
        language = f"pick up the {color} {shape} and place it in the basket"
        tasks.append(
            TaskDef(
                _name(language),
                language,
                SceneSpec(objects, (BASKET,)),
                placements,
                Goal("in", f"{color}_{shape}", "basket"),
                clearance=0.035,
            )
        )
    return tasks


# ---------------------------------------------------------------- spatial suite
_J = 0.012  # jitter (half range, metres) of every body in the spatial layouts


def _around(x: float, y: float, j: float = _J) -> Placement:
    return Placement((x - j, x + j), (y - j, y + j), (-0.3, 0.3))


# (description of the target's place, target xy, other cube xy, plate xy, crate xy); the basket
# stays at the back right. The on-plate / on-crate cubes rest on top of their landmark.
_SPATIAL_LAYOUTS = (
    ("left of the plate", (-0.17, -0.03), (0.03, -0.03), (-0.07, -0.03), (-0.01, 0.12)),
    ("right of the plate", (0.03, -0.03), (-0.17, -0.03), (-0.07, -0.03), (-0.01, 0.12)),
    ("in front of the plate", (-0.07, -0.13), (-0.07, 0.09), (-0.07, -0.02), (0.1, -0.1)),
    ("behind the plate", (-0.07, 0.09), (-0.07, -0.13), (-0.07, -0.02), (0.1, -0.1)),
    ("on the plate", (-0.12, 0.0), (0.05, -0.08), (-0.12, 0.0), (-0.01, 0.12)),
    ("next to the crate", (0.0, -0.09), (-0.12, 0.0), (-0.12, 0.0), (0.0, 0.02)),
    ("on the crate", (-0.05, 0.02), (-0.18, -0.1), (0.07, -0.08), (-0.05, 0.02)),
    ("in front of the crate", (-0.15, -0.12), (-0.15, 0.1), (0.04, -0.05), (-0.15, -0.01)),
    ("between the plate and the crate", (-0.05, -0.06), (-0.05, 0.09), (-0.17, -0.06), (0.07, -0.06)),
    ("far from the plate", (-0.19, 0.1), (0.0, -0.02), (0.07, -0.13), (-0.1, -0.1)),
)


def spatial_suite() -> list[TaskDef]:
    cube_a = ObjectSpec("cube_a", "box", CUBE, COLORS["blue"])
    cube_b = ObjectSpec("cube_b", "box", CUBE, COLORS["blue"])
    tasks = []
    for place, target, other, plate, crate in _SPATIAL_LAYOUTS:
        supports = tuple(
            (cube, fixture)
            for cube, xy in (("cube_a", target), ("cube_b", other))
            for fixture, fxy in (("plate", plate), ("crate", crate))
            if xy == fxy
        )
        placements = {
            "cube_a": _around(*target),
            "cube_b": _around(*other),
            "plate": Placement((plate[0] - 0.008, plate[0] + 0.008), (plate[1] - 0.008, plate[1] + 0.008)),
            "crate": Placement((crate[0] - 0.008, crate[0] + 0.008), (crate[1] - 0.008, crate[1] + 0.008)),
            "basket": Placement((0.15, 0.18), (0.08, 0.11)),
        }
        language = f"pick up the blue cube {place} and place it in the basket"
        tasks.append(
            TaskDef(
                _name(language),
                language,
                SceneSpec((cube_a, cube_b), (PLATE, CRATE, BASKET)),
                placements,
                Goal("in", "cube_a", "basket"),
                clearance=0.006,
                supports=supports,
            )
        )
    return tasks


# ---------------------------------------------------------------- goal suite
_GOALS = (
    ("put the red cube in the basket", Goal("in", "red_cube", "basket")),
    ("put the red cube on the plate", Goal("on", "red_cube", "plate")),
    ("put the blue cube in the basket", Goal("in", "blue_cube", "basket")),
    ("put the blue cube on the plate", Goal("on", "blue_cube", "plate")),
    ("put the green cylinder in the basket", Goal("in", "green_cylinder", "basket")),
    ("stack the red cube on the blue cube", Goal("stack", "red_cube", "blue_cube")),
    ("stack the blue cube on the red cube", Goal("stack", "blue_cube", "red_cube")),
    ("push the red cube onto the yellow square", Goal("zone", "red_cube", "zone")),
    ("push the green cylinder onto the yellow square", Goal("zone", "green_cylinder", "zone")),
    ("press the red button", Goal("press", "button", "button")),
)


def goal_suite() -> list[TaskDef]:
    objects = (_obj("red", "cube"), _obj("blue", "cube"), _obj("green", "cylinder"))
    scene = SceneSpec(
        objects,
        (BASKET, PLATE, ZONE, BUTTON),
        fixed_positions={"zone": (-0.16, -0.13), "button": (0.18, -0.12)},
    )
    # each object near its own spot, chosen so that neither push line (red and green to the zone,
    # front left) passes another object; basket and plate at the back corners
    spots = {"red_cube": (-0.04, -0.005), "blue_cube": (0.01, 0.065), "green_cylinder": (0.04, -0.08)}
    placements = {o.name: _slot(*spots[o.name]) for o in objects}
    placements["basket"] = Placement((-0.2, -0.17), (0.12, 0.15))
    placements["plate"] = Placement((0.14, 0.17), (0.11, 0.14))
    return [TaskDef(_name(lang), lang, scene, placements, goal) for lang, goal in _GOALS]


SUITES = {
    "tabletop_object": object_suite,
    "tabletop_spatial": spatial_suite,
    "tabletop_goal": goal_suite,
}
