"""A training step's AdamW update: torch's CPU loop, ``foreach`` (the trainer's) and ``fused``.

Times one step of the small ResNet-T (quickstart's shapes: 32 px, L = 4, batch 32, 1 thread) with
AdamW's three CPU implementations (the per-parameter loop torch picks on the CPU by default, the
multi-tensor ``foreach`` the trainer asks for, the ``fused`` kernel), interleaved so machine load
hits each alike, and checks which keep the loop's numbers after 20 steps: the trainer takes only
changes that keep them (goldens, shared first stages), so ``foreach`` is taken and ``fused`` is
not. Channels-last convolution weights were tried too and are left out: under torch 2.13 they
corrupt the heap in an ER run's backward pass (docs/report.md, "spread quickstart").

    python benchmarks/bench_optimizer.py [--threads 1] [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from spread.models import PolicyConfig
from spread.models.policy import ResNetTPolicy

VARIANTS = {  # name: AdamW keywords
    "loop (torch's CPU default)": {"foreach": False},
    "foreach (the trainer's)": {"foreach": True},
    "fused": {"fused": True},
}


def make_step(base: torch.nn.Module, options: dict, batch: dict, actions):
    policy = copy.deepcopy(base).train()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3, weight_decay=1e-4, **options)

    def step() -> tuple[float, float]:
        start = time.perf_counter()
        loss = -policy(batch).dist.log_prob(actions).mean()
        optimizer.zero_grad()
        loss.backward()
        update = time.perf_counter()
        optimizer.step()
        end = time.perf_counter()
        return end - start, end - update

    return policy, step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds of 10 steps per variant")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = PolicyConfig.small(image_size=32, joint_dim=7, gripper_dim=2, text_dim=384, seq_len=4)
    torch.manual_seed(0)
    base = ResNetTPolicy(config)
    gen = torch.Generator().manual_seed(1)
    n, length, size = 32, 4, 32
    batch = {
        "agentview_rgb": torch.rand(n, length, 3, size, size, generator=gen),
        "eye_in_hand_rgb": torch.rand(n, length, 3, size, size, generator=gen),
        "joint_states": torch.randn(n, length, 7, generator=gen),
        "gripper_states": torch.randn(n, length, 2, generator=gen),
        "task_emb": torch.randn(n, 384, generator=gen),
    }
    actions = torch.rand(n, length, 7, generator=gen) * 2 - 1

    # the same numbers? 20 steps from one start with the same dropout draws
    weights = {}
    for name, options in VARIANTS.items():
        torch.manual_seed(5)
        policy, step = make_step(base, options, batch, actions)
        for _ in range(20):
            step()
        weights[name] = torch.cat([p.detach().flatten() for p in policy.parameters()])

    steps = {name: make_step(base, options, batch, actions)[1] for name, options in VARIANTS.items()}
    times = {name: ([], []) for name in VARIANTS}
    for _ in range(args.rounds):
        for name, step in steps.items():
            step()  # warm-up after the switch
            for _ in range(10):
                total, update = step()
                times[name][0].append(total)
                times[name][1].append(update)

    reference = next(iter(VARIANTS))
    base_step = statistics.median(times[reference][0])
    print(f"ResNet-T small, 32 px, L = 4, batch 32, {args.threads} thread(s), {args.rounds * 10} steps each")
    print(f"{'variant':30} {'step ms':>8} {'update ms':>10} {'vs loop':>8} {'max |w - loop| after 20':>24}")
    for name, (total, update) in times.items():
        step_ms, update_ms = 1000 * statistics.median(total), 1000 * statistics.median(update)
        diff = (weights[name] - weights[reference]).abs().max().item()
        ratio = statistics.median(total) / base_step
        print(f"{name:30} {step_ms:8.1f} {update_ms:10.2f} {ratio:8.2f} {diff:24.3g}")


if __name__ == "__main__":
    main()
