"""Temporal segmentation of one demonstration by bottom-up agglomeration of adjacent segments.

As LOTUS's ``HierarchicalAgglomorativeTree.agglomoration``: the demonstration is cut into leaves of
``step`` frames (the last leaf takes the remainder once fewer than two steps are left); then, while
more than two segments remain, the adjacent pair with the smallest footprint distance plus a length
penalty ``(len_a + len_b) / (5 * n_segments)`` is merged. The two segments left are the root's
children. ``segments_at(tree, n)`` descends from the root (``find_midlevel_abstraction``) until it
has at least ``n`` segments. Segment bounds are inclusive frame indices; adjacent segments share
their boundary frame, as in LOTUS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Footprint = Literal["mean", "global_pooling", "centroid", "head", "tail", "concat_1"]
Distance = Literal["l2", "l1", "cos"]


def footprint(features: np.ndarray, start: int, end: int, mode: Footprint) -> np.ndarray:
    """One vector summarising frames ``start..end`` (inclusive) of ``features`` (T, D)."""
    middle = (start + end) // 2
    if mode == "mean":
        return np.mean(features[[start, middle, end]], axis=0)
    if mode == "global_pooling":
        return features[start : end + 1].mean(axis=0)
    if mode == "centroid":
        return features[middle]
    if mode == "head":
        return features[start]
    if mode == "tail":
        return features[end]
    if mode == "concat_1":
        return np.concatenate([features[start], features[middle], features[end]])
    raise ValueError(f"unknown footprint {mode!r}")


def distance(a: np.ndarray, b: np.ndarray, mode: Distance) -> float:
    if mode == "l2":
        return float(np.linalg.norm(a - b))
    if mode == "l1":
        return float(np.abs(a - b).sum())
    if mode == "cos":
        return float(1.0 - a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))
    raise ValueError(f"unknown distance {mode!r}")


@dataclass
class Node:
    start: int
    end: int
    level: int
    children: list[int] = field(default_factory=list)

    @property
    def length(self) -> int:
        return self.end - self.start


@dataclass
class SegmentTree:
    nodes: list[Node]
    root: int


def agglomerate(
    features: np.ndarray,
    step: int = 10,
    footprint_mode: Footprint = "global_pooling",
    dist_mode: Distance = "cos",
    length_penalty: bool = True,
) -> SegmentTree:
    """The agglomeration tree of one demonstration's per-step ``features`` (T, D)."""
    n_frames = len(features)
    if n_frames < 2:
        raise ValueError(f"a demonstration of {n_frames} frame(s) cannot be segmented")
    nodes: list[Node] = []
    for start in range(0, n_frames - 1, step):
        last = start + 2 * step >= n_frames - 1  # LOTUS folds a short tail into the last leaf
        nodes.append(Node(start, n_frames - 1 if last else min(start + step, n_frames - 1), 0))
        if last:
            break
    current = list(range(len(nodes)))
    while len(current) > 2:
        costs = []
        for left, right in zip(current[:-1], current[1:]):
            a, b = nodes[left], nodes[right]
            cost = distance(
                footprint(features, a.start, a.end, footprint_mode),
                footprint(features, b.start, b.end, footprint_mode),
                dist_mode,
            )
            if length_penalty:
                cost += (a.length + b.length) / (5.0 * len(current))
            costs.append(cost)
        i = int(np.argmin(costs))  # the first minimum, as list.index(min(...))
        a, b = nodes[current[i]], nodes[current[i + 1]]
        nodes.append(Node(a.start, b.end, max(a.level, b.level) + 1, [current[i], current[i + 1]]))
        current[i : i + 2] = [len(nodes) - 1]
    root_level = max(nodes[k].level for k in current) + 1
    nodes.append(Node(0, 0, root_level, current))
    return SegmentTree(nodes, len(nodes) - 1)


def segments_at(tree: SegmentTree, n_segments: int = 1) -> list[tuple[int, int]]:
    """At least ``n_segments`` segments (start, end), from the root down, in temporal order.

    As LOTUS's ``find_midlevel_abstraction(root, depth)`` with ``min_len=0``, called with depth
    0, 1, ... until it returns ``segment_scale`` segments (leaves are never split further).
    """
    depth = 0
    while True:
        found = _descend(tree, tree.root, depth)
        if len(found) >= n_segments or all(tree.nodes[k].level == 0 for k in found):
            return [(tree.nodes[k].start, tree.nodes[k].end) for k in found]
        depth += 1


def _descend(tree: SegmentTree, index: int, depth: int) -> list[int]:
    out = []
    for child in tree.nodes[index].children:
        if depth == 0 or tree.nodes[child].level == 0:
            out.append(child)
        else:
            out += _descend(tree, child, depth - 1)
    return out


def segment_demo(
    features: np.ndarray, step: int, footprint_mode: Footprint, dist_mode: Distance, n_segments: int
):
    """Segments (start, end) of one demonstration: ``agglomerate`` then ``segments_at``."""
    return segments_at(agglomerate(features, step, footprint_mode, dist_mode), n_segments)
