"""`spread train`: learn a task stream with one method and write OUT/results.json.

    spread train --benchmark tabletop_object --algo spread --seed 0 --out runs/spread0 \
        --preset quick algo.rank=16 train.n_epochs=5

Running the same command again resumes the run from its last checkpoint.
"""

from __future__ import annotations

import argparse
import textwrap

from spread.training.config import PRESET_NAMES, AlgoConfig, algo_names


def algo_keys_help(width: int = 100, indent: int = 35) -> str:
    """The ``algo.*`` keys, grouped by the methods that read them, with defaults and help text."""
    import dataclasses

    from spread.algos import method_settings
    from spread.algos.settings import SETTINGS_GROUPS, describe, group_title

    defaults = AlgoConfig()
    readers = {
        group: [name for name in algo_names() if group in method_settings(name)] for group in SETTINGS_GROUPS
    }
    lines = [
        "algo.* keys (key=value) with their defaults (a preset changes some; docs/training.md),",
        "by the methods that read them (a method ignores the others):",
    ]
    plain = [name for name in algo_names() if not method_settings(name)]
    if plain:
        lines.append(f"  {', '.join(plain)}: none")
    for group, names in readers.items():
        if not names:
            continue
        lines += ["", f"  {', '.join(names)} -- {group_title(group)}:"]
        for f in dataclasses.fields(group):
            head = f"    algo.{f.name}={getattr(defaults, f.name)}"
            lines += textwrap.wrap(
                describe(group, f),
                width,
                initial_indent=f"{head:<{indent}}" if len(head) < indent else head + " ",
                subsequent_indent=" " * indent,
                break_on_hyphens=False,
            )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = algo_keys_help()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--benchmark", required=True, help="e.g. tabletop_object, libero_object")
    parser.add_argument("--algo", required=True, choices=algo_names())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="run folder (resumed if it holds this run)")
    parser.add_argument("--preset", default="quick", choices=PRESET_NAMES)
    parser.add_argument("--force", action="store_true", help="overwrite a run of another config in --out")
    parser.add_argument(
        "--first-stage-cache",
        default=None,
        metavar="DIR",
        help="share the first stage with other runs through DIR (Sequential, ER, EWC, M2Distill and "
        "SPREAD learn it alike; the first run trains and saves it, the others load it)",
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. algo.rank=32"
    )


def run(args: argparse.Namespace) -> int:
    # ConfigError, RunFolderError, RunLockError, CheckpointError, ... become one line in spread.cli.main
    from spread.training.trainer import run_training

    results = run_training(
        args.benchmark,
        args.algo,
        args.seed,
        args.out,
        args.preset,
        args.overrides,
        force=args.force,
        first_stage_cache=args.first_stage_cache,
    )
    metrics = results["metrics"]
    print(
        f"{results['benchmark']} {results['algo']} seed {results['seed']}: "
        f"FWT {metrics['fwt']:.3f}  NBT {metrics['nbt']:.3f}  AUC {metrics['auc']:.3f}"
        f"  -> {args.out}/results.json"
    )
    return 0
