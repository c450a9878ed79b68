"""Scene geometry the scripted experts read from the simulator: object boxes, angles, gripper frames.

Pure functions of MuJoCo's model and data (through robosuite's ``sim``) and numpy arrays; no
expert state. The experts (experts.py) decide what to do with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Box:
    """World-frame extent of an object's collision geometry."""

    center: np.ndarray  # (3,)
    low: np.ndarray  # (3,)
    high: np.ndarray  # (3,)
    minor_axis_yaw: float  # yaw of the shorter horizontal principal axis
    elongation: float  # major / minor horizontal extent

    @property
    def footprint_radius(self) -> float:
        """Half the larger horizontal extent."""
        return float(max(self.high[:2] - self.low[:2]) / 2)


_CORNER_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


def geom_corners(model, data, geom: int) -> np.ndarray:
    """World-frame corners (8, 3) of a geom's bounding box."""
    center, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
    return data.geom_xpos[geom] + (center + _CORNER_SIGNS * half) @ data.geom_xmat[geom].reshape(3, 3).T


def collision_geoms(model, body_id: int) -> list[int]:
    """The geoms of one body that collide (visual-only geometry left out)."""
    return [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body_id and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]


def object_box(sim, body_id: int) -> Box:
    """Corners of every collision geom of the object's subtree, with a 2-D PCA for its yaw."""
    model, data = sim.model._model, sim.data._data
    root = model.body_rootid[body_id]
    corners = []
    for geom in range(model.ngeom):
        if model.body_rootid[model.geom_bodyid[geom]] != root:
            continue
        if model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
            continue  # visual-only geometry
        corners.append(geom_corners(model, data, geom))
    if not corners:
        position = data.xpos[body_id].copy()
        return Box(position, position, position, 0.0, 1.0)
    points = np.concatenate(corners)
    low, high = points.min(axis=0), points.max(axis=0)
    flat = points[:, :2] - points[:, :2].mean(axis=0)
    eigenvalues, eigenvectors = np.linalg.eigh(flat.T @ flat)
    minor = eigenvectors[:, 0]
    elongation = float(np.sqrt(max(eigenvalues[1], 1e-12) / max(eigenvalues[0], 1e-12)))
    return Box((low + high) / 2, low, high, float(np.arctan2(minor[1], minor[0])), elongation)


def xy_distance(points: np.ndarray, box: Box) -> float:
    """Smallest horizontal distance from any of ``points`` (n, 2) to the box's footprint."""
    gap = np.maximum(0.0, np.maximum(box.low[:2] - points, points - box.high[:2]))
    return float(np.sqrt((gap**2).sum(axis=1)).min())


def bearing(vector: np.ndarray) -> float:
    """Yaw of a horizontal vector."""
    return float(np.arctan2(vector[1], vector[0]))


def wrap_half_turn(angle: float) -> float:
    """Angle difference for a two-finger gripper (symmetric under a half turn): in [-pi/2, pi/2)."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2


def gripper_frame(finger_line: np.ndarray, approach: np.ndarray) -> np.ndarray:
    """The gripper frame whose x axis is the line the fingers close along and z axis points
    from the wrist to the fingertips (orthogonal unit vectors)."""
    return np.stack([finger_line, np.cross(approach, finger_line), approach], axis=1)
