"""Check the pipeline-validation experiment's criteria (issue 6) on a folder of runs.

    python experiments/check_validation.py runs/validation [--out DIR] [--seeds 0 1]

Criteria, per suite: freshly learned tasks succeed (mean over methods, seeds and tasks of c_kk
>= 0.8, also listed per method), Sequential forgets (NBT >= 0.3), ER and SPREAD forget less than
Sequential. SPREAD against ER and M2Distill is reported as measured, not judged. Writes
validation.md into DIR (default: RUNS/report) and exits 1 when a criterion fails. ``--seeds``
checks only those seeds' runs (e.g. each seed alone).

Beside each method's mean c_kk stands its mean selection score: the best point of each task's
curve, the score that picked the checkpoint c_kk re-evaluates. The best of several noisy
evaluations is optimistic, so the gap between the two is the selection's optimism, not forgetting.

Under each suite's table, one row per run gives what those means are made of: the diagonal c_kk,
the selection score of each task, the last row of the success matrix (each one evaluation).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from spread.report.aggregate import group_runs, in_paper_order, method_name
from spread.report.runs import load_runs

MIN_FRESH_SUCCESS = 0.8
MIN_SEQUENTIAL_NBT = 0.3


def diagonal(run) -> list[float]:
    """c_kk: each task's success right after it was learnt."""
    return [run.success_matrix[k][k] for k in range(run.n_tasks)]


def selection_scores(run) -> list[float]:
    """Each task's best curve point (ties keep the earliest: the same value)."""
    return [max(curve) for curve in run.curves]


def fresh_success(variant) -> float:
    """Mean of the success-matrix diagonal c_kk over the variant's seeds."""
    return float(np.mean([np.mean(diagonal(run)) for run in variant.runs]))


def selection_score(variant) -> float:
    """Mean over seeds and tasks of the best curve point."""
    return float(np.mean([np.mean(selection_scores(run)) for run in variant.runs]))


def _rates(values) -> str:
    return ", ".join(f"{v:.2f}" for v in values)


def per_run_lines(variants) -> list[str]:
    """One Markdown row per run: c_kk per task, selection scores, last row, mean c_kk, FWT/NBT/AUC."""
    lines = [
        "| method | seed | c_kk | selection scores | last row | mean c_kk | FWT | NBT | AUC |",
        "|:--|:-:|:-:|:-:|:-:|:-:|:-:|:-:|:-:|",
    ]
    for variant in variants:
        for run in sorted(variant.runs, key=lambda r: r.seed):
            fresh = diagonal(run)
            metrics = " | ".join(f"{run.metrics[m] + 0.0:.2f}" for m in ("fwt", "nbt", "auc"))
            lines.append(
                f"| {variant.label} | {run.seed} | {_rates(fresh)} | {_rates(selection_scores(run))} "
                f"| {_rates(run.success_matrix[-1])} | {np.mean(fresh):.2f} | {metrics} |"
            )
    return lines


def check(out: Path, seeds: list[int] | None = None) -> tuple[list[str], bool]:
    runs = [run for run in load_runs([out]).runs if seeds is None or run.seed in seeds]
    if not runs:
        return [f"no runs{'' if seeds is None else f' of seeds {seeds}'} in {out}"], False
    title = "# Pipeline validation" + ("" if seeds is None else f" (seeds {', '.join(map(str, seeds))})")
    lines, ok = [title, ""], True
    for group in group_runs(runs):
        lines += [f"## {group.key.label}", ""]
        for benchmark in group.benchmarks:
            variants = [v for v in group.main_variants() if v.benchmark == benchmark and v.runs]
            by_algo = {v.algo: v for v in in_paper_order(variants)}
            lines += [
                f"### {benchmark}",
                "",
                "| method | seeds | mean c_kk | at selection | FWT | NBT | AUC |",
                "|:--|:-:|:-:|:-:|:-:|:-:|:-:|",
            ]
            for variant in by_algo.values():
                metrics = " | ".join(  # one seed has no standard error to show
                    f"{100 * variant.metric(m)[0]:.1f}"
                    + (f" ± {100 * variant.metric(m)[1]:.1f}" if len(variant.runs) > 1 else "")
                    for m in ("fwt", "nbt", "auc")
                )
                lines.append(
                    f"| {variant.label} | {len(variant.runs)} | {100 * fresh_success(variant):.1f} "
                    f"| {100 * selection_score(variant):.1f} | {metrics} |"
                )
            lines += ["", *per_run_lines(by_algo.values()), ""]
            fresh = float(np.mean([fresh_success(v) for v in by_algo.values()])) if by_algo else float("nan")
            verdicts = [(f"freshly learned tasks succeed: mean c_kk = {fresh:.2f} >= {MIN_FRESH_SUCCESS}",
                         fresh >= MIN_FRESH_SUCCESS)]  # fmt: skip
            seq = by_algo.get("sequential")
            if seq is None:
                verdicts.append(("Sequential runs present", False))
            else:
                seq_nbt = seq.metric("nbt")[0]
                verdicts.append((f"Sequential forgets: NBT = {seq_nbt:.2f} >= {MIN_SEQUENTIAL_NBT}",
                                 seq_nbt >= MIN_SEQUENTIAL_NBT))  # fmt: skip
                for algo in ("er", "spread"):
                    if algo in by_algo:
                        nbt = by_algo[algo].metric("nbt")[0]
                        name = method_name(algo)
                        claim = f"{name} forgets less than Sequential: NBT {nbt:.2f} < {seq_nbt:.2f}"
                        verdicts.append((claim, nbt < seq_nbt))
                    else:
                        verdicts.append((f"{method_name(algo)} runs present", False))
            for name, passed in verdicts:
                lines.append(f"- [{'x' if passed else ' '}] {name}")
                ok &= passed
            if "spread" in by_algo:
                for rival in ("er", "m2distill"):
                    if rival in by_algo:
                        spread, other = by_algo["spread"], by_algo[rival]
                        gaps = {
                            m: 100 * (spread.metric(m)[0] - other.metric(m)[0]) for m in ("fwt", "nbt", "auc")
                        }
                        # + 0.0 turns a rounded -0.0 into 0.0
                        diffs = ", ".join(
                            f"{m.upper()} {round(gap, 1) + 0.0:+.1f}" for m, gap in gaps.items()
                        )
                        name = method_name(rival)
                        lines.append(f"- as measured, SPREAD − {name}: {diffs} (percentage points)")
            lines.append("")
    return lines, ok


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", type=Path, help="a folder of runs (a sweep's --out, or an archive of them)")
    parser.add_argument("--out", type=Path, help="where validation.md goes (default: RUNS/report)")
    parser.add_argument("--seeds", type=int, nargs="+", help="check only the runs of these seeds")
    args = parser.parse_args(argv)
    if not args.runs.is_dir():
        parser.error(f"{args.runs} is not a folder")
    lines, ok = check(args.runs, args.seeds)
    text = "\n".join(lines) + "\n"
    print(text)
    out = args.out or args.runs / "report"
    out.mkdir(parents=True, exist_ok=True)
    (out / "validation.md").write_text(text)
    print("all criteria met" if ok else "SOME CRITERIA FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
