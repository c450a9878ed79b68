"""Sequence windows (LIBERO/robomimic padding), replay selection, batched augmentation."""

import colorsys

import numpy as np
import pytest
import torch

from spread.data import augment
from spread.data.augment import (
    ADJUSTMENTS,
    Augmenter,
    JitterDraw,
    adjust_brightness,
    adjust_contrast,
    adjust_hue,
    apply_jitter,
    color_jitter,
    color_jitter_per_sample,
    draw_jitter,
    random_translate,
)
from spread.data.dataset import (
    DatasetError,
    SequenceDataset,
    concat_batches,
    to_policy_batch,
    window_frame_index,
)
from spread.data.replay import ReplayMemory, select_windows
from spread.training.config import ConfigError, resolve_config

torch.set_num_threads(1)


def make_demo(length: int, offset: float = 0.0, size: int = 8) -> dict:
    t = np.arange(length, dtype=np.float32) + offset
    image = np.zeros((length, size, size, 3), dtype=np.uint8)
    image[:] = (np.arange(length) % 256).astype(np.uint8)[:, None, None, None]
    return {
        "actions": np.repeat(t[:, None], 7, axis=1),
        "agentview_rgb": image,
        "eye_in_hand_rgb": image.copy(),
        "joint_states": np.repeat(t[:, None], 7, axis=1),
        "gripper_states": np.repeat(t[:, None], 2, axis=1),
    }


def test_windows_match_a_hand_example():
    # demo lengths 3 and 2, L = 4: one window per step, padded at the end by the last frame
    index, mask = window_frame_index([3, 2], 4)
    assert index.tolist() == [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2], [3, 4, 4, 4], [4, 4, 4, 4]]
    assert mask.tolist() == [
        [True, True, True, False],
        [True, True, False, False],
        [True, False, False, False],
        [True, True, False, False],
        [True, False, False, False],
    ]


def test_gather_returns_padded_windows_of_every_modality():
    demos = [make_demo(3), make_demo(2, offset=100)]
    ds = SequenceDataset(demos, torch.ones(5), seq_len=4)
    assert len(ds) == 5  # robomimic with pad_seq_length: T windows per demo
    batch = ds.gather(torch.tensor([1, 3]))
    assert batch["actions"][:, :, 0].tolist() == [[1, 2, 2, 2], [100, 101, 101, 101]]
    assert batch["gripper_states"].shape == (2, 4, 2)
    assert batch["agentview_rgb"].shape == (2, 4, 3, 8, 8) and batch["agentview_rgb"].dtype == torch.uint8
    assert batch["agentview_rgb"][0, :, 0, 0, 0].tolist() == [1, 2, 2, 2]
    assert batch["task_emb"].shape == (2, 5)
    policy_batch = to_policy_batch(batch, "cpu")
    assert policy_batch["agentview_rgb"].dtype == torch.float32
    assert policy_batch["agentview_rgb"].max() <= 1.0
    both = SequenceDataset.concat([ds, SequenceDataset([make_demo(2)], torch.zeros(5), seq_len=4)])
    assert len(both) == 7
    last = both.gather(torch.tensor([5, 0]))
    assert last["task_emb"][:, 0].tolist() == [0.0, 1.0]
    assert last["actions"][0, :, 0].tolist() == [0, 1, 1, 1]
    assert concat_batches(batch, last)["actions"].shape == (4, 4, 7)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.pop("joint_states"), "has no observation 'joint_states'"),
        (lambda d: d.update(actions=d["actions"][:, :6]), r"expected \(T, 7\)"),
        (lambda d: d.update(gripper_states=d["gripper_states"][:-1]), "has 2 steps but actions have 3"),
        (lambda d: d["actions"].__setitem__((0, 0), np.nan), "NaN or inf"),
        (lambda d: d.update(agentview_rgb=d["agentview_rgb"].astype(np.float32)), "expected uint8"),
    ],
)
def test_bad_demos_are_refused(change, message):
    demo = make_demo(3)
    change(demo)
    with pytest.raises(DatasetError, match=message):
        SequenceDataset([demo], torch.ones(4), seq_len=4, source="task.hdf5")
    with pytest.raises(DatasetError, match="no demonstrations"):
        SequenceDataset([], torch.ones(4))
    with pytest.raises(DatasetError, match="task_emb"):
        SequenceDataset([make_demo(3)], torch.ones(2, 2))


def test_replay_selection_modes_and_sampling():
    assert select_windows(10, 4, "first", seed=0).tolist() == [0, 1, 2, 3]
    uniform = select_windows(100, 10, "uniform", seed=3)
    assert len(set(uniform.tolist())) == 10 and uniform.tolist() == sorted(uniform.tolist())
    assert uniform.tolist() == select_windows(100, 10, "uniform", seed=3).tolist()
    assert uniform.tolist() != select_windows(100, 10, "uniform", seed=4).tolist()
    assert uniform.max() > 20  # spread over the task, not the first windows
    assert select_windows(5, 10, "uniform", seed=0).tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="choose from uniform, first"):
        select_windows(5, 2, "random", seed=0)

    memory = ReplayMemory(n_memories=3, mode="first", batch_size=4, seed=0)
    ds_a = SequenceDataset([make_demo(5)], torch.zeros(3), seq_len=2)
    ds_b = SequenceDataset([make_demo(5, offset=50)], torch.ones(3), seq_len=2)
    memory.add_task(ds_a, 0)
    memory.add_task(ds_b, 1)
    seen = set()
    for _ in range(3):  # 12 draws cover the 6 remembered windows twice (a permutation cycle)
        batch = memory.sample()
        assert batch["actions"].shape == (4, 2, 7)
        seen |= {float(a) for a in batch["actions"][:, 0, 0]}
    assert seen == {0.0, 1.0, 2.0, 50.0, 51.0, 52.0}
    state = memory.state_dict()
    expected = memory.sample()["actions"]
    restored = ReplayMemory(n_memories=3, mode="first", batch_size=4, seed=99)
    restored.load_state_dict(state, [ds_a, ds_b])
    assert torch.equal(restored.sample()["actions"], expected)
    with pytest.raises(ValueError, match="remembers 2 tasks"):
        restored.load_state_dict(state, [ds_a])


def test_random_translate_draws_libero_offsets_per_sample_with_replicated_border():
    """robomimic's CropRandomizer as LIBERO pads it: translation 4 -> pad 2, offsets 0..3 (shift -2..+1)."""
    n, size, pad = 300, 6, 2
    x = torch.arange(n * size * size, dtype=torch.float32).reshape(n, 1, size, size)
    out = random_translate(x, 2 * pad, torch.Generator().manual_seed(0))
    assert out.shape == x.shape
    padded = torch.nn.functional.pad(x, (pad,) * 4, mode="replicate")
    offsets = []
    for i in range(n):  # each sample is exactly one crop of its own padded image
        found = [(r, c) for r in range(2 * pad + 1) for c in range(2 * pad + 1)
                 if torch.equal(out[i], padded[i, :, r : r + size, c : c + size])]  # fmt: skip
        assert len(found) == 1, i
        offsets.append(found[0])
    assert {r for r, _ in offsets} == {c for _, c in offsets} == set(range(2 * pad))
    assert len(set(offsets)) == (2 * pad) ** 2  # rows and columns drawn independently, per sample


def test_hue_shift_matches_colorsys_in_float64():
    rng = np.random.default_rng(0)
    pixels = rng.random((3, 4, 5))
    shifted = adjust_hue(torch.from_numpy(pixels), 0.2).numpy()
    for i in range(4):
        for j in range(5):
            h, s, v = colorsys.rgb_to_hsv(*pixels[:, i, j])
            expected = colorsys.hsv_to_rgb((h + 0.2) % 1.0, s, v)
            np.testing.assert_allclose(shifted[:, i, j], expected, atol=1e-9)


def test_color_jitter_and_augmenter_keep_range_and_are_seeded():
    x = torch.rand(4, 6, 3, 8, 8)
    a = color_jitter(x, torch.Generator().manual_seed(1))
    b = color_jitter(x, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.min() >= 0 and a.max() <= 1
    batch = {"agentview_rgb": torch.rand(3, 2, 3, 16, 16), "eye_in_hand_rgb": torch.rand(3, 2, 3, 16, 16)}
    augmenter = Augmenter(seed=0, translation=8)
    state = augmenter.state_dict()
    out = augmenter(batch)
    assert out["agentview_rgb"].shape == (3, 2, 3, 16, 16)
    assert not torch.equal(out["agentview_rgb"], batch["agentview_rgb"])
    again = Augmenter(seed=5)
    again.load_state_dict(state)
    assert torch.equal(again(batch)["eye_in_hand_rgb"], out["eye_in_hand_rgb"])
    assert torch.equal(Augmenter(0, enabled=False)(batch)["agentview_rgb"], batch["agentview_rgb"])


def _scalar_jitter(image: torch.Tensor, draw: JitterDraw, i: int) -> torch.Tensor:
    """Sample ``i`` of a draw, adjusted alone with float factors in its order (the reference)."""
    if not draw.apply[i]:
        return image
    for op in draw.order[i].tolist():
        image = ADJUSTMENTS[op](image, draw.factors[op, i].item())
    return image


def test_per_sample_jitter_is_one_draw_per_sample_shared_by_cameras_and_steps():
    image = torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(0))
    frames = image.expand(16, 2, 3, 8, 8).clone()  # 16 samples, 2 identical steps per camera
    batch = {"agentview_rgb": frames, "eye_in_hand_rgb": frames.clone()}
    out = Augmenter(seed=3, translation=0)(batch)  # default "sample", no translation
    agent, eye = out["agentview_rgb"], out["eye_in_hand_rgb"]
    assert torch.equal(agent, eye)  # both cameras of a sample: the same jitter
    assert torch.equal(agent[:, 0], agent[:, 1])  # and every time step
    jittered = [i for i in range(16) if not torch.equal(agent[i, 0], image)]
    assert len(jittered) >= 10
    for a in jittered:  # two samples of one batch: different jitter
        for b in jittered:
            assert a == b or not torch.allclose(agent[a, 0], agent[b, 0], atol=1e-3)


def test_per_sample_jitter_is_skipped_with_probability_epsilon():
    draw = draw_jitter(200_000, torch.Generator().manual_seed(0))
    assert abs(draw.apply.float().mean().item() - 0.9) < 0.003
    assert draw.factors[:3].min() >= 0.7 and draw.factors[:3].max() <= 1.3
    assert draw.factors[3].min() >= -0.3 and draw.factors[3].max() <= 0.3
    assert abs(draw.factors[:3].mean().item() - 1.0) < 0.003 and abs(draw.factors[3].mean().item()) < 0.003
    x = torch.rand(64, 2, 3, 4, 4, generator=torch.Generator().manual_seed(1))
    draw = draw_jitter(64, torch.Generator().manual_seed(2))
    out = apply_jitter(x, draw)
    for i in range(64):  # skipped samples are left bit-identical, the others changed
        assert torch.equal(out[i], x[i]) != bool(draw.apply[i])


def test_per_sample_op_order_varies_between_samples_and_matters():
    order = draw_jitter(2000, torch.Generator().manual_seed(0)).order
    assert torch.equal(order.sort(dim=1).values, torch.arange(4).expand(2000, 4))  # permutations
    assert len({tuple(row) for row in order.tolist()}) == 24
    counts = torch.stack([(order[:, 0] == op).sum() for op in range(4)]).float()
    assert counts.min() > 400  # each op first in ~1/4 of the samples
    x = torch.rand(2, 3, 3, 8, 8, generator=torch.Generator().manual_seed(1))
    x[1] = x[0]
    factors = torch.tensor([[1.3, 1.3], [0.7, 0.7], [1.0, 1.0], [0.0, 0.0]])
    order = torch.tensor([[0, 1, 2, 3], [1, 0, 2, 3]])  # brightness then contrast, and the reverse
    out = apply_jitter(x, JitterDraw(torch.tensor([True, True]), factors, order))
    assert not torch.allclose(out[0], out[1], atol=1e-3)
    draw = JitterDraw(torch.tensor([True, True]), factors, order)
    for i in range(2):
        torch.testing.assert_close(out[i], _scalar_jitter(x[i], draw, i), atol=1e-6, rtol=0)
    first = adjust_contrast(adjust_brightness(x[0], 1.3), 0.7)  # brightness then contrast
    assert not torch.allclose(first, adjust_brightness(adjust_contrast(x[0], 0.7), 1.3), atol=1e-3)


def test_per_sample_jitter_equals_the_scalar_adjustments_of_each_sample_alone(monkeypatch):
    x = torch.rand(40, 4, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    generator = torch.Generator().manual_seed(1)
    state = generator.get_state()
    draw = draw_jitter(40, generator)
    generator.set_state(state)
    out = color_jitter_per_sample(x, generator)  # the same draw, from the same generator state
    assert not draw.apply.all() and draw.apply.any()
    for i in range(40):
        torch.testing.assert_close(out[i], _scalar_jitter(x[i], draw, i), atol=1e-6, rtol=0)
    assert out.min() >= 0 and out.max() <= 1
    for piece_bytes in (1, 3 * x[0].numel() * 4):  # CPU pieces of 1 and 3 samples: the same result
        monkeypatch.setattr(augment, "CPU_PIECE_BYTES", piece_bytes)
        assert torch.equal(apply_jitter(x, draw), out)


def test_batch_jitter_is_one_draw_for_the_whole_batch_as_before():
    """ "batch" is the previous behaviour: ``color_jitter`` (one draw, epsilon 0.05), then the crop."""
    generator = torch.Generator().manual_seed(123)
    batch = {
        key: torch.rand(3, 2, 3, 16, 16, generator=generator) for key in ("agentview_rgb", "eye_in_hand_rgb")
    }
    augmenter = Augmenter(seed=7, translation=8, color_jitter="batch")
    reference = torch.Generator().manual_seed(7)
    for _ in range(4):
        out = augmenter(batch)
        stacked = torch.cat([batch["agentview_rgb"], batch["eye_in_hand_rgb"]], dim=1)
        stacked = color_jitter(stacked, reference)
        flat = random_translate(stacked.reshape(3, -1, 16, 16), 8, reference).reshape(stacked.shape)
        torch.testing.assert_close(out["agentview_rgb"], flat[:, :2], rtol=0, atol=0)
        torch.testing.assert_close(out["eye_in_hand_rgb"], flat[:, 2:], rtol=0, atol=0)
    sample = Augmenter(seed=7, translation=8)(batch)  # the default is the per-sample jitter
    assert not torch.equal(
        sample["agentview_rgb"],
        Augmenter(seed=7, translation=8, color_jitter="batch")(batch)["agentview_rgb"],
    )
    off = Augmenter(seed=7, translation=0, color_jitter="off")(batch)
    assert torch.equal(off["agentview_rgb"], batch["agentview_rgb"])


def test_color_jitter_config_key_is_checked():
    assert resolve_config("tabletop_object", "spread").train.color_jitter == "sample"
    for mode in ("sample", "batch", "off"):
        cfg = resolve_config("tabletop_object", "spread", overrides=[f"train.color_jitter={mode}"])
        assert cfg.train.color_jitter == mode
    with pytest.raises(
        ConfigError, match="train.color_jitter='bogus' is not valid; choose from sample, batch, off"
    ):
        resolve_config("tabletop_object", "spread", overrides=["train.color_jitter=bogus"])
    with pytest.raises(ValueError, match="color_jitter='bogus'"):
        Augmenter(0, color_jitter="bogus")


def _robomimic_windows(demos: list[np.ndarray], seq_len: int) -> list[np.ndarray]:
    """robomimic's SequenceDataset as LIBERO configures it, written out independently: demos in
    numeric order, one window per step, padded with the demo's last step."""
    windows = []
    for steps in demos:
        for start in range(len(steps)):
            rows = [min(start + j, len(steps) - 1) for j in range(seq_len)]
            windows.append(steps[rows])
    return windows


def test_first_memory_is_libero_truncated_sequence_dataset(tmp_path):
    # LIBERO's ER keeps TruncatedSequenceDataset(dataset, n_memories): the first n windows of the
    # task's SequenceDataset, whose demos robomimic sorts by number (demo_2 before demo_10)
    import h5py

    lengths = {f"demo_{i}": 3 + (i * 7) % 5 for i in range(12)}
    path = tmp_path / "task_demo.hdf5"
    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        data.attrs["language"] = "pick it up"
        written = ["demo_10", "demo_2", "demo_0", "demo_11", "demo_1"] + [f"demo_{i}" for i in range(3, 10)]
        for name in written:
            number, length = int(name.split("_")[1]), lengths[name]
            code = (100 * number + np.arange(length, dtype=np.float32))[:, None]  # (demo, step) in one number
            group = data.create_group(name)
            group["actions"] = np.repeat(code, 7, axis=1)
            obs = group.create_group("obs")
            obs["joint_states"] = np.repeat(code, 7, axis=1)
            obs["gripper_states"] = np.repeat(code, 2, axis=1)
            image = np.zeros((length, 4, 4, 3), dtype=np.uint8)
            obs["agentview_rgb"] = image
            obs["eye_in_hand_rgb"] = image
    in_order = [np.full(lengths[f"demo_{i}"], 100 * i) + np.arange(lengths[f"demo_{i}"]) for i in range(12)]
    n_memories, seq_len = 23, 4  # spans several demos and ends inside one
    expected = np.stack(_robomimic_windows(in_order, seq_len)[:n_memories])

    dataset = SequenceDataset.from_file(path, torch.zeros(3), seq_len=seq_len)
    memory = ReplayMemory(n_memories=n_memories, mode="first", batch_size=n_memories, seed=5)
    chosen = memory.add_task(dataset, task_position=3)
    assert chosen.tolist() == list(range(n_memories))
    remembered = dataset.gather(chosen)["actions"][:, :, 0].numpy()
    np.testing.assert_array_equal(remembered, expected)
    # a replay batch is drawn from exactly those windows, each once per permutation cycle
    drawn = memory.sample()["actions"][:, :, 0].numpy()
    assert sorted(map(tuple, drawn)) == sorted(map(tuple, expected))
