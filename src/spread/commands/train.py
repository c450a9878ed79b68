"""`spread train`: learn a task stream with one method and write OUT/results.json.

    spread train --benchmark tabletop_object --algo spread --seed 0 --out runs/spread0 \
        --preset quick algo.rank=16 train.n_epochs=5

Running the same command again resumes the run from its last checkpoint.
"""

from __future__ import annotations

import argparse
import textwrap

from spread.training.config import PRESET_NAMES, AlgoConfig, algo_names


def _key_lines(prefix: str, group: type, defaults: object, width: int, indent: int) -> list[str]:
    """``prefix.key=default   type: help`` for every field of a declared settings group."""
    import dataclasses

    from spread.algos.settings import describe

    lines = []
    for f in dataclasses.fields(group):
        head = f"    {prefix}.{f.name}={getattr(defaults, f.name)}"
        lines += textwrap.wrap(
            describe(group, f),
            width,
            initial_indent=f"{head:<{indent}}" if len(head) < indent else head + " ",
            subsequent_indent=" " * indent,
            break_on_hyphens=False,
        )
    return lines


def config_keys_help(width: int = 100, indent: int = 35) -> str:
    """Every config key with its default (the dataclasses', which are `paper`'s) and help text:
    the sections', then the ``algo.*`` keys grouped by the methods that read them."""
    import dataclasses

    from spread.algos import method_settings
    from spread.algos.settings import SETTINGS_GROUPS, group_title
    from spread.training.config import RunConfig

    defaults = RunConfig()
    lines = [
        "config keys (key=value, after the options or between them), with the `paper` defaults; a preset",
        "changes some (spread train ... --print-config shows the resolved config; docs/training.md):",
    ]
    for section in dataclasses.fields(RunConfig):
        value = getattr(defaults, section.name)
        if section.name == "algo" or not dataclasses.is_dataclass(value):
            continue
        lines += ["", f"  {section.name} -- {(type(value).__doc__ or '').strip()}:"]
        lines += _key_lines(section.name, type(value), value, width, indent)
    lines += ["", "  algo.* keys, by the methods that read them (another method's key is ignored):"]
    plain = [name for name in algo_names() if not method_settings(name)]
    if plain:
        lines.append(f"  {', '.join(plain)}: none")
    algo_defaults = AlgoConfig()
    for group in SETTINGS_GROUPS:
        names = [name for name in algo_names() if group in method_settings(name)]
        if names:
            lines += ["", f"  {', '.join(names)} -- {group_title(group)}:"]
            lines += _key_lines("algo", group, algo_defaults, width, indent)
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = config_keys_help()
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
        "--print-config",
        action="store_true",
        help="print the resolved config (preset, then overrides, validated) as JSON and exit",
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. algo.rank=32"
    )


def run(args: argparse.Namespace) -> int:
    # ConfigError, RunFolderError, RunLockError, CheckpointError, ... become one line in spread.cli.main
    if args.print_config:
        from spread.training.config import resolve_config

        cfg = resolve_config(args.benchmark, args.algo, args.seed, args.preset, args.overrides)
        print(cfg.to_json())
        return 0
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
