"""Training throughput on the CPU cores: more torch threads in one run, or one run per core?

Times one training step of the small ResNet-T (``spread.models.policy.time_train_step``, random
data) at 1 thread and at ``--threads`` threads in one process, then in ``--threads`` processes of 1
thread each at once, and prints the steps per second of each and the ratios. On this project's
2-core machine a second thread is worth far less than a second process (docs/report.md, "spread
quickstart"), which is what decides how a sweep should use the cores.

    python benchmarks/bench_threads.py                     # quickstart's shapes: 32 px, L = 4
    python benchmarks/bench_threads.py --batch 64 --teacher  # ER / SPREAD's steps (+ replay, teacher)
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time


def step_seconds(
    threads: int, batch: int, image_size: int, seq_len: int, teacher: bool, repeats: int
) -> float:
    import torch

    torch.set_num_threads(threads)
    from spread.models import PolicyConfig
    from spread.models.policy import time_train_step

    config = PolicyConfig.small(
        image_size=image_size, joint_dim=7, gripper_dim=2, text_dim=384, seq_len=seq_len
    )
    return min(time_train_step(config, batch, repeats, teacher=teacher) for _ in range(2))


def _worker(args: tuple, queue) -> None:
    queue.put(step_seconds(1, *args))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="threads in one run, and runs at once")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--image-size", type=int, default=32)
    parser.add_argument("--seq-len", type=int, default=4)
    parser.add_argument("--teacher", action="store_true", help="add a frozen teacher's forward (SPREAD)")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    shape = (args.batch, args.image_size, args.seq_len, args.teacher, args.repeats)

    one = step_seconds(1, *shape)
    many_threads = step_seconds(args.threads, *shape)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    workers = [ctx.Process(target=_worker, args=(shape, queue)) for _ in range(args.threads)]
    start = time.perf_counter()
    for worker in workers:
        worker.start()
    per_process = [queue.get() for _ in workers]
    for worker in workers:
        worker.join()
    print(f"batch {args.batch}, {args.image_size} px, L = {args.seq_len}, teacher {args.teacher}")
    print(f"  1 thread, 1 run:            {one * 1e3:7.1f} ms a step, {1 / one:6.1f} steps/s")
    rate = 1 / many_threads
    print(
        f"  {args.threads} threads, 1 run:           {many_threads * 1e3:7.1f} ms a step, {rate:6.1f} steps/s"
    )
    total = sum(1 / s for s in per_process)
    print(
        f"  1 thread each, {args.threads} runs at once: "
        f"{', '.join(f'{s * 1e3:.1f}' for s in per_process)} ms a step, {total:6.1f} steps/s in all"
    )
    print(
        f"  throughput over 1 thread: {args.threads} threads {one / many_threads:.2f}x, "
        f"{args.threads} runs {total * one:.2f}x ({time.perf_counter() - start:.0f} s for the runs)"
    )


if __name__ == "__main__":
    main()
