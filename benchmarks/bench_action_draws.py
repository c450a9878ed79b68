"""Cost of per-episode action streams: one lockstep policy call with and without a generator per row.

    python benchmarks/bench_action_draws.py                        # quick preset's policy, 20 episodes
    python benchmarks/bench_action_draws.py --preset paper --image-size 128 --seq 10

An evaluation with a seed gives every episode its own ``torch.Generator`` (docs/data_and_evaluation.md,
"Action draws"); ``sample_gmm`` then draws row by row. This times, for N episodes side by side:

- the GMM draw alone (``sample_gmm`` on the head's mixture): torch's global stream, one generator,
  one generator per row;
- the whole policy call a lockstep step makes (``act_from_tokens`` on an (N, L) window of cached
  tokens, plus encoding the one new frame per episode), with the shared stream and per row.

The variants run interleaved in rotating order and the process's CPU time is the clock, so other
jobs on a shared machine affect them alike; the script prints medians and the per-row overhead.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from spread.models.gmm import sample_gmm
from spread.models.policy import PolicyConfig, ResNetTPolicy

JOINT_DIM, GRIPPER_DIM, TEXT_DIM = 7, 2, 384  # LIBERO proprio, MiniLM text embedding


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return 1e3 * statistics.median(times)


def interleaved(variants: dict, rounds: int, repeats: int) -> dict[str, float]:
    """Median milliseconds per call of each variant, ``rounds`` rotations of ``repeats`` calls."""
    for fn in variants.values():
        fn()  # warm-up
    samples: dict[str, list[float]] = {name: [] for name in variants}
    names = list(variants)
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            samples[name].append(median_ms(variants[name], repeats))
    return {name: statistics.median(values) for name, values in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=("small", "paper"), default="small")
    parser.add_argument("--image-size", type=int, default=32, help="the quick preset's 32 px")
    parser.add_argument("--seq", type=int, default=4, help="window length L (quick: 4)")
    parser.add_argument("--episodes", type=int, default=20, help="rows N of a lockstep call")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--repeats", type=int, default=50, help="calls per round")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    make_config = PolicyConfig.small if args.preset == "small" else PolicyConfig.paper
    config = make_config(JOINT_DIM, GRIPPER_DIM, TEXT_DIM, image_size=args.image_size, seq_len=args.seq)
    torch.manual_seed(0)
    policy = ResNetTPolicy(config).eval()
    n, size = args.episodes, args.image_size
    frame = {
        "agentview_rgb": torch.rand(n, 1, 3, size, size),
        "eye_in_hand_rgb": torch.rand(n, 1, 3, size, size),
        "joint_states": torch.randn(n, 1, JOINT_DIM),
        "gripper_states": torch.randn(n, 1, GRIPPER_DIM),
        "task_emb": torch.randn(n, TEXT_DIM),
    }
    with torch.no_grad():
        new_tokens = policy.encode_tokens(frame)
        window = {name: t.repeat(1, args.seq, 1) for name, t in new_tokens.items()}
        action_token = policy.temporal(window)[:, -1]
        dist = policy.head(action_token, low_noise=config.eval_noise == "low")
    one = torch.Generator().manual_seed(0)
    rows = [torch.Generator().manual_seed(i) for i in range(n)]
    print(
        f"{args.preset} policy, {size}x{size} px, L = {args.seq}, N = {n} episodes, "
        f"{dist.mixture_distribution.probs.shape[-1]}-mode GMM over {dist.event_shape[0]}-D actions, "
        f"{args.threads} thread(s), CPU time, medians of {args.rounds} rounds x {args.repeats} calls"
    )

    draw = interleaved(
        {
            "global stream": lambda: sample_gmm(dist),
            "one generator": lambda: sample_gmm(dist, one),
            "one generator per row": lambda: sample_gmm(dist, rows),
        },
        args.rounds,
        args.repeats,
    )
    for name, ms in draw.items():
        print(f"  sample_gmm, {name:22s} {ms:7.3f} ms")

    @torch.no_grad()
    def step(generator):
        policy.encode_tokens(frame)  # the new frame of every episode
        return policy.act_from_tokens(window, generator)

    call = interleaved(
        {"shared stream": lambda: step(None), "per row": lambda: step(rows)},
        args.rounds,
        max(1, args.repeats // 5),
    )
    for name, ms in call.items():
        print(f"  lockstep policy call, {name:13s} {ms:7.2f} ms")
    overhead = call["per row"] - call["shared stream"]
    print(
        f"  per-row draws: +{draw['one generator per row'] - draw['global stream']:.3f} ms per draw "
        f"(x{draw['one generator per row'] / draw['global stream']:.1f}); "
        f"+{overhead:.2f} ms per lockstep call ({100 * overhead / call['shared stream']:+.1f}%)"
    )


if __name__ == "__main__":
    main()
