"""Segments clustered into skills: BUDS's spectral clustering and LOTUS's incremental rule.

A ``Segment`` is (demo, start, end, skill) with inclusive frame bounds inside its demonstration.

``cluster_segments`` follows LOTUS's ``agglomoration_func``: each demo's segments (from
segmentation.py) get a footprint (``concat_1`` of the per-step features, times ``scale``), spectral
clustering (rbf affinity, "discretize" labels) groups them into ``K`` skills, adjacent segments of
one skill are merged, the merged segments are clustered again, labels are renumbered by first
appearance, and every skill whose segments are on average shorter than ``min_length`` frames is
dissolved into its neighbours (into the nearer one by footprint distance), until none is left.

``SkillLibrary.add_task`` is LOTUS's ``add_new_data`` for a new task: each of its segments joins
the skill of the nearest per-task "small centre" (the medoid of one skill's segments of one task,
cosine distance) that holds at least 5 segments (or is its skill's only centre), unless that
distance exceeds the largest distance between the centres of that skill (1 when it has one
centre): then it opens a new skill. New skills with fewer than 15 segments are then folded into
the nearest centre with at least 10 segments (or its skill's only centre), labels are made
contiguous and adjacent segments of one skill merged. No skill is dissolved for its length here.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass

import numpy as np

from spread.skills.segmentation import Distance, Footprint, distance, footprint

# LOTUS's add_new_data / reassign_small_clusters constants (its code, libero_object and goal)
MIN_CENTER_SIZE = 5  # a centre a new segment may join
NEW_SKILL_MIN_SIZE = 15  # a new skill smaller than this is folded into an old one
REASSIGN_CENTER_SIZE = 10  # a centre that may take a folded segment


@dataclass
class Segment:
    demo: int
    start: int
    end: int
    skill: int

    @property
    def length(self) -> int:
        return self.end - self.start


def merge_adjacent(segments: list[Segment]) -> list[Segment]:
    """Adjacent segments (of one demo, in order) of the same skill become one."""
    out: list[Segment] = []
    for seg in segments:
        if out and out[-1].skill == seg.skill and out[-1].demo == seg.demo:
            out[-1] = Segment(seg.demo, out[-1].start, seg.end, seg.skill)
        else:
            out.append(Segment(seg.demo, seg.start, seg.end, seg.skill))
    return out


def spectral_labels(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """sklearn's SpectralClustering(rbf, discretize), as LOTUS; fewer points than k: one label each."""
    from sklearn.cluster import SpectralClustering

    if len(points) <= k:
        return np.arange(len(points))
    model = SpectralClustering(n_clusters=k, assign_labels="discretize", affinity="rbf", random_state=seed)
    return model.fit(points).labels_


def _footprints(segs, features, mode, scale):
    return np.stack([footprint(features[s.demo], s.start, s.end, mode) * scale for s in segs])


def cluster_segments(
    demo_segments: list[list[tuple[int, int]]],
    features: list[np.ndarray],
    k: int,
    min_length: int,
    scale: float = 0.01,
    segment_footprint: Footprint = "concat_1",
    dist_mode: Distance = "cos",
    seed: int = 0,
) -> list[list[Segment]]:
    """Per demo, its segments labelled with skills 0..K'-1 (K' <= k), as LOTUS's first clustering."""
    segs = [Segment(d, s, e, -1) for d, bounds in enumerate(demo_segments) for s, e in bounds]
    for seg, label in zip(
        segs, spectral_labels(_footprints(segs, features, segment_footprint, scale), k, seed)
    ):
        seg.skill = int(label)
    merged = merge_adjacent(segs)
    labels = spectral_labels(_footprints(merged, features, segment_footprint, scale), k, seed)
    order = list(dict.fromkeys(int(label) for label in labels))  # renumber by first appearance
    for seg, label in zip(merged, labels):
        seg.skill = order.index(int(label))
    lengths = defaultdict(list)
    for seg in merged:
        lengths[seg.skill].append(seg.length)
    short = {skill for skill, values in lengths.items() if np.mean(values) < min_length}
    per_demo = [[s for s in merged if s.demo == d] for d in range(len(demo_segments))]
    per_demo = [
        _dissolve(segs, short, features[d], segment_footprint, dist_mode) for d, segs in enumerate(per_demo)
    ]
    kept = sorted({s.skill for segs in per_demo for s in segs})
    for segs in per_demo:
        for seg in segs:
            seg.skill = kept.index(seg.skill)
    return per_demo


def _dissolve(segs, short, features, mode, dist_mode) -> list[Segment]:
    """Merge each segment of a too-short skill into the nearer neighbour, until none is left."""
    segs = merge_adjacent(segs)
    while len(segs) > 1 and any(s.skill in short for s in segs):
        i = next(k for k, s in enumerate(segs) if s.skill in short)
        if i == 0:
            neighbour = 1
        elif i == len(segs) - 1:
            neighbour = i - 1
        else:
            here = footprint(features, segs[i].start, segs[i].end, mode)
            before = distance(here, footprint(features, segs[i - 1].start, segs[i - 1].end, mode), dist_mode)
            after = distance(here, footprint(features, segs[i + 1].start, segs[i + 1].end, mode), dist_mode)
            neighbour = i - 1 if before < after else i + 1
        lo, hi = sorted((i, neighbour))
        segs[lo : hi + 1] = [Segment(segs[i].demo, segs[lo].start, segs[hi].end, segs[neighbour].skill)]
        segs = merge_adjacent(segs)
    return segs


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(1.0 - a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))


@dataclass
class LibraryEntry:
    footprint: np.ndarray
    skill: int
    task: int


class SkillLibrary:
    """Every segment's footprint with its skill and task: what LOTUS's incremental rule compares to."""

    def __init__(self, entries: list[LibraryEntry] | None = None):
        self.entries = list(entries or [])

    @property
    def n_skills(self) -> int:
        return 1 + max((e.skill for e in self.entries), default=-1)

    def add(self, footprints: np.ndarray, skills, task: int) -> None:
        self.entries += [LibraryEntry(np.asarray(f), int(s), task) for f, s in zip(footprints, skills)]

    def centers(self) -> dict[tuple[int, int], tuple[np.ndarray, int]]:
        """(skill, task) -> (medoid footprint under cosine distance, number of segments)."""
        groups = defaultdict(list)
        for e in self.entries:
            groups[(e.skill, e.task)].append(e.footprint)
        out = {}
        for key, members in groups.items():
            sums = [sum(_cosine(a, b) for b in members) for a in members]
            out[key] = (members[int(np.argmin(sums))], len(members))
        return out

    def assign(self, point: np.ndarray, task: int) -> int:
        """LOTUS's ``assign_or_create_new_cluster``: the skill ``point`` joins (a new id opens one)."""
        centers = self.centers()
        per_skill = Counter(skill for skill, _ in centers)
        ranked = sorted(centers.items(), key=lambda item: _cosine(point, item[1][0]))
        nearest, nearest_distance = None, None
        for (skill, _), (center, size) in ranked:
            if size >= MIN_CENTER_SIZE or per_skill[skill] == 1:
                nearest, nearest_distance = skill, _cosine(point, center)
                break
        if nearest is None:  # every centre small (a few demos; LOTUS's code fails here): the nearest
            (nearest, _), (center, _) = ranked[0]
            nearest_distance = _cosine(point, center)
        same = [center for (skill, _), (center, _) in centers.items() if skill == nearest]
        spread = max((_cosine(a, b) for a in same for b in same), default=0.0) if len(same) > 1 else 1.0
        skill = self.n_skills if nearest_distance > spread else nearest
        self.entries.append(LibraryEntry(np.asarray(point), skill, task))
        return skill

    def fold_small_new_skills(self, old_n_skills: int) -> None:
        """LOTUS's ``reassign_small_clusters`` then ``make_labels_continuous``."""
        centers = self.centers()
        sizes = Counter(e.skill for e in self.entries)
        per_skill = Counter(skill for skill, _ in centers)
        for e in self.entries:
            if e.skill < old_n_skills or sizes[e.skill] >= NEW_SKILL_MIN_SIZE:
                continue
            options = []
            for (skill, task), (center, size) in centers.items():
                own = skill == e.skill and task == e.task
                small_new = skill >= old_n_skills and size < NEW_SKILL_MIN_SIZE
                if not own and not small_new:
                    options.append((_cosine(e.footprint, center), skill, size))
            for _, skill, size in sorted(options, key=lambda o: o[0]):
                if size >= REASSIGN_CENTER_SIZE or per_skill[skill] == 1:
                    e.skill = skill
                    break
        # every old skill keeps its id (they never lose members); new ids close their gaps
        used = sorted({e.skill for e in self.entries})
        for e in self.entries:
            e.skill = used.index(e.skill)

    def add_task(
        self,
        demo_segments: list[list[tuple[int, int]]],
        features: list[np.ndarray],
        task: int,
        scale: float = 0.01,
        segment_footprint: Footprint = "concat_1",
    ) -> list[list[Segment]]:
        """Label a new task's segments by the incremental rule; the library then holds them."""
        old_n = self.n_skills
        before = len(self.entries)
        segs = [Segment(d, s, e, -1) for d, bounds in enumerate(demo_segments) for s, e in bounds]
        for seg in segs:
            seg.skill = self.assign(
                footprint(features[seg.demo], seg.start, seg.end, segment_footprint) * scale, task
            )
        self.fold_small_new_skills(old_n)
        for seg, entry in zip(segs, self.entries[before:]):
            seg.skill = entry.skill
        # the library keeps the merged segments' footprints, as LOTUS's X for the next task
        del self.entries[before:]
        per_demo = [merge_adjacent([s for s in segs if s.demo == d]) for d in range(len(demo_segments))]
        merged = [s for demo in per_demo for s in demo]
        self.add(_footprints(merged, features, segment_footprint, scale), [s.skill for s in merged], task)
        return per_demo
