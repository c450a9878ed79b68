"""Share of training-step time spent waiting for data (target < 5 %).

Builds an in-memory SequenceDataset of synthetic LIBERO-shaped demos (uint8 images, 7-D
actions), a replay memory over an old task, and times, per training step:

  data     gather the current batch + the replay batch by index, move it to the device, to float
  augment  LIBERO's colour jitter (``--color-jitter``, default "sample") + random translation,
           batched on the device
  compute  forward, loss, backward, optimizer step of the ResNet-T policy

then, on the same batches, the augmentation cost per batch of the two colour jitters, "sample"
(LIBERO ResNet-T's per-sample BatchWiseImgColorJitterAug) against "batch" (one draw per batch), and
"off" (translation only, so the jitter's own cost is the difference), the calls rotating which goes
first, and the ratio sample / batch.

    python benchmarks/bench_data.py --policy small --image-size 64 --steps 20
    python benchmarks/bench_data.py --policy paper --image-size 128 --device cuda
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from spread.data.augment import COLOR_JITTER_MODES, Augmenter
from spread.data.dataset import SequenceDataset, to_policy_batch
from spread.data.replay import ReplayMemory
from spread.models import PolicyConfig, ResNetTPolicy


def synthetic_dataset(n_demos: int, length: int, size: int, seq_len: int, seed: int) -> SequenceDataset:
    rng = np.random.default_rng(seed)
    demos = [
        {
            "actions": rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            "agentview_rgb": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
            "eye_in_hand_rgb": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
            "joint_states": rng.normal(size=(length, 7)).astype(np.float32),
            "gripper_states": rng.normal(size=(length, 2)).astype(np.float32),
        }
        for _ in range(n_demos)
    ]
    return SequenceDataset(demos, torch.from_numpy(rng.normal(size=384).astype(np.float32)), seq_len)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", choices=("small", "paper"), default="small")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--demos", type=int, default=20)
    parser.add_argument("--length", type=int, default=120)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--color-jitter", choices=COLOR_JITTER_MODES, default="sample")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    current = synthetic_dataset(args.demos, args.length, args.image_size, 10, 0)
    old = synthetic_dataset(args.demos, args.length, args.image_size, 10, 1)
    if device.type == "cuda":  # whole task datasets live on the GPU, as the trainer puts them
        current.to(device), old.to(device)
    memory = ReplayMemory(1000, "uniform", args.batch, seed=0)
    memory.add_task(old, 0)
    build = PolicyConfig.paper if args.policy == "paper" else PolicyConfig.small
    policy = ResNetTPolicy(build(7, 2, 384, image_size=args.image_size)).to(device)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4, weight_decay=1e-4)
    augmenter = Augmenter(seed=0, color_jitter=args.color_jitter)
    generator = torch.Generator().manual_seed(0)
    totals = {"data": 0.0, "augment": 0.0, "compute": 0.0}
    autocast = (
        torch.autocast("cuda", torch.bfloat16)
        if device.type == "cuda"
        else torch.autocast("cpu", enabled=False)
    )
    for step in range(args.steps + 2):  # two warm-up steps
        sync(device)
        t0 = time.perf_counter()
        windows = torch.randint(len(current), (args.batch,), generator=generator)
        batch = to_policy_batch(memory.mix(current.gather(windows)), device)
        sync(device)
        t1 = time.perf_counter()
        batch = augmenter(batch)
        sync(device)
        t2 = time.perf_counter()
        with autocast:
            loss = -policy(batch).dist.log_prob(batch["actions"]).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        sync(device)
        t3 = time.perf_counter()
        if step >= 2:
            totals["data"] += t1 - t0
            totals["augment"] += t2 - t1
            totals["compute"] += t3 - t2
    total = sum(totals.values())
    step_s = total / args.steps
    print(
        f"device {device} | policy {args.policy} {args.image_size}px | batch {args.batch} + {args.batch} "
        f"replay | {len(current)} windows in memory"
    )
    for name, value in totals.items():
        print(f"  {name:8s} {1000 * value / args.steps:8.2f} ms/step  {100 * value / total:5.1f} %")
    print(f"  step     {1000 * step_s:8.2f} ms   data-wait share {100 * totals['data'] / total:.2f} %")
    compare_jitter(args, current, memory, device, generator)


def compare_jitter(args, current, memory, device, generator) -> None:
    """Augmentation time per batch (jitter + translation) of "sample" vs "batch" on the same batches."""
    augmenters = {mode: Augmenter(seed=0, color_jitter=mode) for mode in ("sample", "batch", "off")}
    totals = dict.fromkeys(augmenters, 0.0)
    for step in range(args.steps + 1):  # one warm-up batch
        windows = torch.randint(len(current), (args.batch,), generator=generator)
        batch = to_policy_batch(memory.mix(current.gather(windows)), device)
        modes = list(augmenters)[step % 3 :] + list(augmenters)[: step % 3]
        for mode in modes:
            sync(device)
            start = time.perf_counter()
            augmenters[mode](batch)
            sync(device)
            if step >= 1:
                totals[mode] += time.perf_counter() - start
    shape = tuple(batch["agentview_rgb"].shape)
    print(f"augmentation per batch ({shape[0]} samples x 2 cameras x {shape[1]} steps x {shape[2:]})")
    for mode, value in totals.items():
        alone = 1000 * (value - totals["off"]) / args.steps
        jitter = "" if mode == "off" else f"   jitter alone {alone:8.2f} ms"
        print(f"  {mode:8s} {1000 * value / args.steps:8.2f} ms/batch{jitter}")
    ratio = (totals["sample"] - totals["off"]) / (totals["batch"] - totals["off"])
    print(f"  sample / batch  {totals['sample'] / totals['batch']:.2f} (jitter alone {ratio:.2f})")


if __name__ == "__main__":
    main()
