"""A run's log (TensorBoard, and wandb through a stand-in module): one global step axis, the lr,
the loss terms, per-task success, the success matrix per stage, videos, a loaded first stage, and
a resumed run that logs each entry once."""

import sys
import types

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from spread.training import resolve_config
from spread.training.trainer import Trainer
from test_trainer import BENCH, smoke

torch.set_num_threads(1)
TB = "log.tensorboard=true"  # the smoke preset logs nothing


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


def read_log(out) -> EventAccumulator:
    log = EventAccumulator(str(out / "tb"), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    log.Reload()
    return log


def points(log: EventAccumulator, tag: str) -> list[tuple[int, float]]:
    return [(event.step, event.value) for event in log.Scalars(tag)]


def steps(log: EventAccumulator, tag: str) -> list[int]:
    return [step for step, _ in points(log, tag)]


def values(log: EventAccumulator, tag: str) -> list[float]:
    return [value for _, value in points(log, tag)]


def text(log: EventAccumulator, tag: str) -> list[str]:
    return [b"".join(e.tensor_proto.string_val).decode() for e in log.Tensors(f"{tag}/text_summary")]


def test_a_run_logs_lr_losses_success_and_the_matrix_on_one_step_axis(tmp_path, demo_dir):
    results = smoke("er", tmp_path / "run", demo_dir, TB)
    log = read_log(tmp_path / "run")
    expected = {"train/lr", "loss/bc", "loss/total", "progress/stage", "progress/epoch", "success/mean"}
    expected |= {"metrics/fwt", "metrics/nbt", "metrics/auc"}
    expected |= {f"{kind}/task{k}" for kind in ("curve", "success") for k in range(2)}
    assert expected <= set(log.Tags()["scalars"])
    # the axis: optimizer steps since the run began, so stage 1 goes on where stage 0 ended
    total = results["timings"]["steps"]
    assert points(log, "progress/stage") == [(0, 0.0), (total // 2, 1.0)]
    assert steps(log, "loss/total") == [total // 2, total]
    assert values(log, "train/lr")[0] == pytest.approx(resolve_config(BENCH, "er", 0, "smoke").train.lr)
    for k in range(2):  # c[k, k, epoch] at each evaluated epoch, each task from its stage's start
        assert values(log, f"curve/task{k}") == pytest.approx(results["curves"][k], abs=1e-6)
        assert steps(log, f"curve/task{k}")[0] == k * total // 2
    matrix = results["success_matrix"]
    assert steps(log, "success/task0") == [total // 2, total] and steps(log, "success/task1") == [total]
    assert values(log, "success/task0") == pytest.approx([matrix[0][0], matrix[1][0]], abs=1e-6)
    assert values(log, "success/task1") == pytest.approx([matrix[1][1]], abs=1e-6)
    assert [image.step for image in log.Images("success_matrix")] == [total // 2, total]


def test_a_run_that_loads_its_first_stage_logs_that_stage(tmp_path, demo_dir):
    cache = tmp_path / "first_stages"
    longer = "train.first_stage_epochs=2"  # a curve and an lr that change over the stage
    smoke("sequential", tmp_path / "trained", demo_dir, TB, longer, first_stage_cache=cache)
    loaded = smoke("er", tmp_path / "loaded", demo_dir, TB, longer, first_stage_cache=cache)
    assert loaded["first_stage_shared"]
    trained_log, loaded_log = read_log(tmp_path / "trained"), read_log(tmp_path / "loaded")
    end = steps(trained_log, "progress/stage")[1]  # where stage 0 ended
    for tag in ("curve/task0", "loss/bc", "train/lr", "success/task0", "progress/stage", "progress/epoch"):
        stage0 = [(step, value) for step, value in points(trained_log, tag) if step <= end]
        assert [(step, value) for step, value in points(loaded_log, tag) if step <= end] == stage0, tag
    assert len(loaded_log.Images("success_matrix")) == 2
    assert points(trained_log, "first_stage/loaded") == [(end, 0.0)]
    assert points(loaded_log, "first_stage/loaded") == [(0, 1.0)]
    (key,) = [path.stem for path in cache.glob("*.safetensors")]
    assert loaded["first_stage"]["key"] == key
    assert key in text(loaded_log, "first_stage")[0] and "loaded" in text(loaded_log, "first_stage")[0]
    assert key in text(trained_log, "first_stage")[0]


class Crash(Exception):
    pass


def test_a_resumed_run_logs_each_entry_once(tmp_path, demo_dir, monkeypatch):
    """A crash after stage 1's epoch 1 was logged but before its checkpoint: the resumed run logs
    that epoch again, and what the crashed process logged past its checkpoint is hidden."""
    real, crashed = Trainer._checkpoint, []

    def crash_once(self, progress, *args, **kwargs):
        if (progress["stage"], progress["epoch"]) == (1, 1) and not crashed:
            crashed.append(True)
            raise Crash
        return real(self, progress, *args, **kwargs)

    monkeypatch.setattr(Trainer, "_checkpoint", crash_once)
    out = tmp_path / "run"
    with pytest.raises(Crash):
        smoke("er", out, demo_dir, TB)
    results = smoke("er", out, demo_dir, TB)
    assert results["timings"]["resumed"] == 1
    log = read_log(out)
    for tag in log.Tags()["scalars"]:
        assert steps(log, tag) == sorted(set(steps(log, tag))), tag
    total = results["timings"]["steps"]
    assert steps(log, "loss/total") == [total // 2, total]
    assert values(log, "curve/task1") == pytest.approx(results["curves"][1], abs=1e-6)
    assert [image.step for image in log.Images("success_matrix")] == [total // 2, total]


class FakeWandb(types.ModuleType):
    """What RunLogger uses of wandb: init, a run's log / define_metric / summary / finish, Image, Video."""

    class Image:
        def __init__(self, data, **kwargs):
            self.data = data

    class Video:
        def __init__(self, data, **kwargs):
            self.data = data

    class Run:
        def __init__(self, **kwargs):
            self.init_kwargs, self.logged, self.metrics, self.summary = kwargs, [], [], {}
            self.finished = False

        def log(self, row: dict) -> None:
            self.logged.append(row)

        def define_metric(self, name: str, step_metric: str | None = None) -> None:
            self.metrics.append((name, step_metric))

        def finish(self) -> None:
            self.finished = True

    def __init__(self):
        super().__init__("wandb")
        self.runs = []

    def init(self, **kwargs):
        self.runs.append(self.Run(**kwargs))
        return self.runs[-1]


def test_wandb_gets_the_same_entries_on_the_global_step(tmp_path, demo_dir, monkeypatch):
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    out = tmp_path / "run"
    results = smoke("er", out, demo_dir, "log.wandb=true", "log.videos=true")
    (run,) = fake.runs
    assert run.init_kwargs["resume"] == "allow" and run.init_kwargs["project"] == "spread"
    assert run.init_kwargs["id"] == (out / "wandb" / "spread_run_id").read_text().strip()  # kept for a resume
    assert ("*", "global_step") in run.metrics and run.finished
    keys = set().union(*run.logged)
    assert {"train/lr", "loss/bc", "curve/task0", "curve/task1", "success/task1", "success_matrix"} <= keys
    assert {"video/task0", "video/task1"} <= keys
    logged_steps = [row["global_step"] for row in run.logged]
    assert logged_steps == sorted(logged_steps) and logged_steps[-1] == results["timings"]["steps"]
    images = [row["success_matrix"] for row in run.logged if "success_matrix" in row]
    assert len(images) == 2 and all(isinstance(image, FakeWandb.Image) for image in images)
    assert all(isinstance(row["video/task0"], FakeWandb.Video) for row in run.logged if "video/task0" in row)


def test_recorded_evaluation_videos_are_saved_and_logged(tmp_path, demo_dir):
    out = tmp_path / "run"
    smoke("sequential", out, demo_dir, TB, "log.videos=true")
    files = sorted(path.name for path in (out / "videos").glob("*.mp4"))
    assert [name.rsplit("_", 1)[0] for name in files] == ["stage0_task0", "stage1_task0", "stage1_task1"]
    log = read_log(out)
    assert len(log.Images("video/task0")) == 2 and len(log.Images("video/task1")) == 1
    assert log.Images("video/task1")[0].encoded_image_string.startswith(b"GIF8")  # an animated image
    assert text(log, "video/task1")[0].endswith(files[2])
