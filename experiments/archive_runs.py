"""Copy the result files of a grid's finished runs into a small folder that can be published.

    python experiments/archive_runs.py runs/validation docs/results/validation

For every complete run under RUNS it copies ``results.json`` (which holds the run's whole
configuration, success matrix, curves and metrics), ``sweep_request.json`` and the evaluations
``spread eval RUN --out RUN/eval/<name>`` completed (as ``eval_<name>.json``) to the same place
under DEST, without checkpoints or policies: ``spread report DEST`` then rebuilds every table and
figure but the videos, and a copy of DEST put back under a runs folder lets ``spread sweep`` skip
those runs. Paths under RUNS (the demo cache, say) are written relative to RUNS, so the archive
names no folder of the machine that ran the grid; any other absolute path stops the copy, with
its key named. Running runs are listed and left out, unless ``--running``: then they are archived
too, with their newest checkpoint (``checkpoints/latest.json`` and the folder it names, ~1 MB for
``libero-cpu``), so a run longer than a machine's lease goes on elsewhere.

With ``--policies`` each archived run also keeps its ``config.json`` and the policy of its last
stage (``policies/stage_<k>``, ~1 MB for ``libero-cpu``), so that ``spread eval`` can evaluate it
on another machine. With ``--first-stages`` the archive also keeps the grid's first-stage cache
(``RUNS/first_stages``, ~1 MB a key for ``long`` and ``libero-cpu``): runs resumed elsewhere from
the same code then start from the same first stage as those already archived, not from one that
another kind of CPU trains to other digits (docs/training.md, "One first stage").

    python experiments/archive_runs.py --restore runs/libero24 docs/results/libero24

puts an archive back under RUNS on a fresh machine: complete runs as they are (a sweep skips them),
running runs as their checkpoint alone (the trainer takes the results so far from it, and the
sweep resumes the run there), and archived first stages into RUNS/first_stages. Nothing already
under RUNS is touched: a run there is newer.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from spread.integrity import CHANGED, DIGEST_KEY, digest_matches, signed
from spread.results import RESULTS_FILE
from spread.sweep import FIRST_STAGE_CACHE, REQUEST_FILE
from spread.training.checkpoint import CheckpointError, CheckpointStore, saved_policy_stages, stage_policy_dir
from spread.training.first_stage import FirstStageCache

CHECKPOINTS = "checkpoints"


class ArchiveError(ValueError):
    """A run that cannot be archived as it is (it names an absolute path outside the grid)."""


def relative_paths(value: Any, root: Path, file: Path, key: str = "") -> Any:
    """``value`` with every string under ``root`` made relative to it; other absolute paths refused."""
    if isinstance(value, dict):
        return {k: relative_paths(v, root, file, f"{key}.{k}" if key else k) for k, v in value.items()}
    if isinstance(value, list):
        return [relative_paths(v, root, file, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, str) and value.startswith("/"):
        if not Path(value).is_relative_to(root):
            raise ArchiveError(f"{file}: key {key!r}: {value!r} is an absolute path outside {root}")
        return str(Path(value).relative_to(root))
    return value


def read_json(path: Path) -> Any:
    try:
        content = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ArchiveError(f"{path}: not JSON ({error})") from None
    if digest_matches(content) is False:
        raise ArchiveError(f"{path}: {CHANGED}")
    return content


def newest_checkpoint(run_dir: Path) -> list[Path]:
    """``checkpoints/latest.json`` and the files of the folder it names (a run that has none: [])."""
    store = CheckpointStore(run_dir / CHECKPOINTS)
    try:
        folder = store.latest_folder()
    except CheckpointError as error:
        raise ArchiveError(str(error)) from None
    if folder is None:
        return []
    if not folder.is_dir():
        raise ArchiveError(f"{folder}: the checkpoint that {store.pointer} names is missing")
    return [store.pointer, *sorted(p for p in folder.iterdir() if p.is_file())]


def last_policy(run_dir: Path) -> list[Path]:
    """The files of the run's last saved stage policy (none saved: [])."""
    stages = saved_policy_stages(run_dir)
    if not stages:
        return []
    return sorted(p for p in stage_policy_dir(run_dir, stages[-1]).iterdir() if p.is_file())


def archive(
    runs: Path, dest: Path, running: bool = False, policies: bool = False, first_stages: bool = False
) -> tuple[list[Path], list[Path]]:
    """Archive every complete run under ``runs`` into ``dest`` (and, if ``running``, every running
    one with its newest checkpoint; if ``policies``, each one's config.json and last stage policy;
    if ``first_stages``, the first-stage cache); returns (archived, left out)."""
    runs, inside = runs.resolve(), dest.resolve()
    archived, left_out = [], []
    snapshots = FirstStageCache(runs / FIRST_STAGE_CACHE).snapshot_files() if first_stages else []
    checksums = [relative_paths(read_json(meta), runs, meta) for _, meta in snapshots]  # its source run
    for results_path in sorted(runs.rglob(RESULTS_FILE)):
        run_dir = results_path.parent
        if run_dir.is_relative_to(inside):  # an archive kept inside the grid's folder
            continue
        results = read_json(results_path)
        status = results.get("status")
        if status != "complete" and not (running and status == "running"):
            left_out.append(run_dir)
            continue
        binaries = newest_checkpoint(run_dir) if status == "running" else []
        target = dest / run_dir.relative_to(runs)
        files = {RESULTS_FILE: relative_paths(results, runs, results_path)}
        request_path = run_dir / REQUEST_FILE
        if request_path.exists():
            files[REQUEST_FILE] = relative_paths(read_json(request_path), runs, request_path)
        for path in sorted(run_dir.glob("eval/*/eval.json")):  # `spread eval RUN --out RUN/eval/X`
            evaluation = read_json(path)
            if evaluation.get("status") == "complete":  # one still running resumes where it is
                files[f"eval_{path.parent.name}.json"] = relative_paths(evaluation, runs, path)
        if policies and (run_dir / "config.json").is_file():
            config_path = run_dir / "config.json"
            files["config.json"] = relative_paths(read_json(config_path), runs, config_path)
            binaries += last_policy(run_dir)
        target.mkdir(parents=True, exist_ok=True)
        for name, content in files.items():  # everything checked before anything is written
            if isinstance(content, dict) and DIGEST_KEY in content:
                content = signed(content)  # its paths were made relative
            (target / name).write_text(json.dumps(content, indent=1) + "\n")
        shutil.rmtree(target / CHECKPOINTS, ignore_errors=True)  # an older one, or the run is done
        for path in binaries:
            copy = target / path.relative_to(run_dir)
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, copy)
        archived.append(run_dir)
    for (data, meta), checksum in zip(snapshots, checksums, strict=True):
        (dest / FIRST_STAGE_CACHE).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(data, dest / FIRST_STAGE_CACHE / data.name)  # the data before what validates it
        (dest / FIRST_STAGE_CACHE / meta.name).write_text(json.dumps(checksum, indent=1) + "\n")
    return archived, left_out


def restore(dest: Path, runs: Path) -> list[Path]:
    """Put the archive ``dest`` back under ``runs``; returns the run folders written there."""
    restored = []
    for results_path in sorted(dest.rglob(RESULTS_FILE)):
        source = results_path.parent
        target = runs / source.relative_to(dest)
        if target.exists():
            continue
        if read_json(results_path).get("status") == "complete":
            shutil.copytree(source, target)
        elif (source / CHECKPOINTS).is_dir():  # the results so far are in the checkpoint
            shutil.copytree(source / CHECKPOINTS, target / CHECKPOINTS)
            if (source / REQUEST_FILE).is_file():
                shutil.copyfile(source / REQUEST_FILE, target / REQUEST_FILE)
        else:
            continue
        restored.append(target)
    for data, meta in FirstStageCache(dest / FIRST_STAGE_CACHE).snapshot_files():
        target = runs / FIRST_STAGE_CACHE
        if not (target / meta.name).exists():
            target.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(data, target / data.name)
            shutil.copyfile(meta, target / meta.name)
    return restored


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="a folder of run folders (a sweep's --out)")
    parser.add_argument("dest", type=Path, help="where the archive goes (created)")
    parser.add_argument("--running", action="store_true", help="archive running runs with their checkpoint")
    parser.add_argument("--policies", action="store_true", help="keep each run's last stage policy")
    parser.add_argument("--first-stages", action="store_true", help="keep the grid's first-stage cache")
    parser.add_argument("--restore", action="store_true", help="copy the archive DEST back into RUNS")
    args = parser.parse_args(argv)
    if args.restore:
        if not args.dest.is_dir():
            return 0  # nothing archived yet
        try:
            restored = restore(args.dest, args.runs)
        except ArchiveError as error:
            print(f"archive_runs: {error}", file=sys.stderr)
            return 1
        print(f"restored {len(restored)} runs from {args.dest} into {args.runs}")
        return 0
    if not args.runs.is_dir():
        print(f"archive_runs: {args.runs} is not a folder", file=sys.stderr)
        return 2
    try:
        archived, left_out = archive(
            args.runs, args.dest, running=args.running, policies=args.policies, first_stages=args.first_stages
        )
    except ArchiveError as error:
        print(f"archive_runs: {error}", file=sys.stderr)
        return 1
    for run_dir in left_out:
        print(f"left out (still running): {run_dir.relative_to(args.runs.resolve())}")
    print(f"archived {len(archived)} {'' if args.running else 'complete '}runs into {args.dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
