"""Training windows inside skill segments, their subgoal frames and the meta-controller's targets.

As LOTUS's ``SubtaskSequenceDataset`` (sub-skills) and ``MetaPolicySequenceDataset``
(meta-controller): a window starts at every frame of a segment and never leaves it (its steps past
the segment's end repeat the segment's last frame). A sub-skill window's subgoal is the agentview
frame ``horizon`` steps after the window's last real step, capped at the segment's end, one subgoal
for the whole window. The meta-controller learns, at every frame ``t``, the skill of the segment
holding ``t`` (a boundary frame belongs to the earlier segment) and the subgoal embedding that
skill's subgoal encoder gives the frame ``min(segment end, t + horizon)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from spread.skills.clustering import Segment


@dataclass
class TaskSegments:
    """One task's dataset (a ``SequenceDataset``) and the skill segments of the demos it uses."""

    dataset: object
    segments: list[list[Segment]]  # per demo, in temporal order
    task_emb_row: int = 0

    def demo_offset(self, demo: int) -> int:
        return sum(self.dataset.demo_lengths[:demo])

    def frame_segments(self):
        """(first frame, last frame, skill) in the dataset's concatenated frames, every used demo."""
        for demo, segs in enumerate(self.segments):
            offset = self.demo_offset(demo)
            for seg in segs:
                yield offset + seg.start, offset + seg.end, seg.skill


def _window_rows(first: int, last: int, seq_len: int) -> torch.Tensor:
    starts = torch.arange(first, last + 1)
    return (starts[:, None] + torch.arange(seq_len)[None]).clamp(max=last)


def skill_windows(
    task: TaskSegments, skill: int, seq_len: int, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(frame rows (W, L), subgoal frame (W,)) of every window of ``skill``'s segments."""
    rows, goals = [], []
    for first, last, label in task.frame_segments():
        if label != skill:
            continue
        window = _window_rows(first, last, seq_len)
        last_real = (torch.arange(first, last + 1) + seq_len - 1).clamp(max=last)
        rows.append(window)
        goals.append((last_real + horizon).clamp(max=last))
    if not rows:
        return torch.empty(0, seq_len, dtype=torch.long), torch.empty(0, dtype=torch.long)
    return torch.cat(rows), torch.cat(goals)


def meta_frames(task: TaskSegments, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per meta frame: (frame, skill, subgoal frame); a segment's last frame is the next one's first."""
    frames, skills, goals = [], [], []
    for demo, segs in enumerate(task.segments):
        offset = task.demo_offset(demo)
        for k, seg in enumerate(segs):
            stop = seg.end + 1 if k == len(segs) - 1 else seg.end
            t = torch.arange(seg.start, stop)
            frames.append(offset + t)
            skills.append(torch.full_like(t, seg.skill))
            goals.append(offset + (t + horizon).clamp(max=seg.end))
    return torch.cat(frames), torch.cat(skills), torch.cat(goals)


def meta_window_rows(task: TaskSegments, seq_len: int) -> torch.Tensor:
    """Frame rows (W, L) of the meta-controller's windows: inside segments, over its targets' frames."""
    rows = []
    for demo, segs in enumerate(task.segments):
        offset = task.demo_offset(demo)
        for k, seg in enumerate(segs):
            last = seg.end if k == len(segs) - 1 else seg.end - 1
            if last >= seg.start:
                rows.append(_window_rows(offset + seg.start, offset + last, seq_len))
    return torch.cat(rows)
