"""`spread sweep`: a grid of runs (benchmarks × methods × seeds × override sets), on Ray or in sequence.

Each run writes to ``OUT/<benchmark>/<algo>/seed<k>`` (``OUT/<benchmark>/<algo>/<variant>/seed<k>``
for a variant: its own overrides, by their leaf keys, e.g. ``rank=16``). The sweep is idempotent:
a run whose results.json is complete for the same request is skipped; an interrupted one is
started again with the same command and the trainer resumes it; a failed run is reported and
does not stop the others. The sweep ends with the aggregate report (``OUT/report``).

Ray is optional (``pip install ".[ray]"``): ``--backend ray`` runs each run as a Ray task with
the declared ``--cpus-per-run`` / ``--gpus-per-run`` on a local Ray instance, or on an existing
cluster given ``--address``; without Ray the same grid runs in sequence.

A grid file (JSON, or YAML with PyYAML installed) may hold the same settings::

    benchmarks: [tabletop_object, tabletop_goal]
    algos: [sequential, er, spread]
    seeds: [0, 1, 2]            # or a count: 3
    preset: quick
    overrides: [train.n_epochs=5]       # applied to every run
    variants:                           # override sets; [] is the default config
      - []
      - {algos: [spread], overrides: [algo.rank=12]}
"""

from __future__ import annotations

import hashlib
import json
import re
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spread.machine import usable_cores
from spread.results import RESULTS_FILE, ResultsError, read_results

REQUEST_FILE = "sweep_request.json"  # what the sweep asked of a run folder, to recognise it again
DEFAULT_TAG = "default"
MAX_SEED_COUNT = 10_000  # a grid larger than this is a typo, not a plan
MAX_TAG_LENGTH = 80
GRID_KEYS = ("benchmarks", "algos", "seeds", "preset", "overrides", "variants")


class SweepError(ValueError):
    """A grid that cannot be run (unknown name, malformed override or grid file)."""


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid; ``overrides`` are ``key=value`` strings sorted by key."""

    benchmark: str
    algo: str
    seed: int
    preset: str
    overrides: tuple[str, ...] = ()
    # where demonstrations are cached ("" = OUT/demos); not part of a run's identity
    demo_root: str = field(default="", compare=False)
    # the overrides that tell this variant from its method's others (not the grid's common ones):
    # its folder's name; () = the method's default variant, which needs none
    variant: tuple[str, ...] = field(default=(), compare=False)

    @property
    def tag(self) -> str:
        """The variant's short name ("" for the default): its own overrides by their leaf keys."""
        return overrides_tag(item.split("=", 1)[0].rsplit(".", 1)[-1] + "=" + item.split("=", 1)[1]
                             for item in self.variant) if self.variant else ""  # fmt: skip

    def run_dir(self, out: Path) -> Path:
        return Path(out) / self.name

    @property
    def name(self) -> str:
        """``<benchmark>/<method>/seed<k>``, with ``<variant>/`` before the seed for a variant."""
        variant = f"{self.tag}/" if self.tag else ""
        return f"{self.benchmark}/{self.algo}/{variant}seed{self.seed}"

    def request(self) -> dict[str, Any]:
        return {
            "benchmark": self.benchmark,
            "algo": self.algo,
            "seed": self.seed,
            "preset": self.preset,
            "overrides": list(self.overrides),
        }


@dataclass(frozen=True)
class Variant:
    """An override set, optionally restricted to some methods or benchmarks."""

    overrides: tuple[str, ...] = ()
    algos: tuple[str, ...] | None = None
    benchmarks: tuple[str, ...] | None = None


@dataclass
class Outcome:
    spec: RunSpec
    state: str  # "skipped" (already complete) | "complete" | "failed"
    seconds: float = 0.0
    error: str = ""


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}``; a later value for a key wins."""
    from spread.training.config import ConfigError, split_override

    parsed: dict[str, str] = {}
    for item in items:
        try:
            key, value = split_override(item)
        except ConfigError as err:
            raise SweepError(str(err)) from None
        parsed[key] = value
    return parsed


def overrides_tag(overrides: Iterable[str]) -> str:
    """A folder name for an override set: readable, filesystem-safe, unique.

    ``()`` -> ``default``; ``("rank=16", "n_epochs=5")`` -> ``n_epochs=5,rank=16``;
    ``("algo.rank=16", "train.n_epochs=5")`` ->
    ``algo.rank=16,train.n_epochs=5``. Characters outside ``[A-Za-z0-9._=+-]`` become ``_``;
    a long tag is cut and suffixed with a hash of the full set so two sets never share a folder.
    """
    items = sorted(overrides)
    if not items:
        return DEFAULT_TAG
    text = ",".join(items)
    safe = re.sub(r"[^A-Za-z0-9._=+,-]", "_", text)
    if safe != text or len(safe) > MAX_TAG_LENGTH:
        digest = hashlib.sha1(text.encode()).hexdigest()[:8]
        safe = f"{safe[: MAX_TAG_LENGTH - 9]}~{digest}"
    return safe


def _names(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list | tuple) or not value or not all(isinstance(v, str) for v in value):
        raise SweepError(f"{what} must be a non-empty list of names, got {value!r}")
    return tuple(value)


def _seeds(value: Any) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if not 1 <= value <= MAX_SEED_COUNT:
            raise SweepError(f"seeds: a count must be in [1, {MAX_SEED_COUNT}], got {value}")
        return tuple(range(value))
    if not isinstance(value, list | tuple) or not value:
        raise SweepError(f"seeds must be a count or a non-empty list of integers, got {value!r}")
    for seed in value:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise SweepError(f"seeds: {seed!r} is not a non-negative integer")
    if len(set(value)) != len(value):
        raise SweepError(f"seeds: {list(value)} repeats a seed")
    return tuple(value)


def _variant(entry: Any, index: int) -> Variant:
    where = f"variants[{index}]"
    if isinstance(entry, list | tuple):
        return Variant(overrides=tuple(entry))
    if isinstance(entry, dict):
        unknown = set(entry) - {"overrides", "algos", "benchmarks"}
        if unknown:
            raise SweepError(f"{where}: unknown key(s) {sorted(unknown)}; use overrides, algos, benchmarks")
        overrides = entry.get("overrides", [])
        if not isinstance(overrides, list):
            raise SweepError(f"{where}.overrides must be a list of key=value strings")
        return Variant(
            overrides=tuple(overrides),
            algos=_names(entry["algos"], f"{where}.algos") if "algos" in entry else None,
            benchmarks=_names(entry["benchmarks"], f"{where}.benchmarks") if "benchmarks" in entry else None,
        )
    raise SweepError(f"{where} must be a list of overrides or a mapping, got {entry!r}")


def expand_grid(
    benchmarks: Iterable[str],
    algos: Iterable[str],
    seeds: Iterable[int],
    preset: str = "quick",
    overrides: Iterable[str] = (),
    variants: Iterable[Variant] = (Variant(),),
) -> list[RunSpec]:
    """Every run of the grid, in a stable order (benchmark, variant, algo, seed); no duplicates."""
    benchmarks, algos, seeds, variants = list(benchmarks), list(algos), list(seeds), list(variants)
    _check_names(benchmarks, algos, preset)
    common = parse_overrides(overrides)
    specs: list[RunSpec] = []
    seen: set[RunSpec] = set()
    for benchmark in benchmarks:
        for variant in variants or [Variant()]:
            own = parse_overrides(variant.overrides)
            for algo in algos:
                if variant.algos is not None and algo not in variant.algos:
                    continue
                if variant.benchmarks is not None and benchmark not in variant.benchmarks:
                    continue
                # an algo.* override goes to the methods that read it (a grid's lambda is not ER's)
                reads = _reads(algo)
                merged = {k: v for k, v in {**common, **own}.items() if reads(k)}
                items = tuple(sorted(f"{k}={v}" for k, v in merged.items()))
                variant_items = tuple(
                    sorted(f"{k}={v}" for k, v in own.items() if common.get(k) != v and reads(k))
                )
                for seed in seeds:
                    spec = RunSpec(benchmark, algo, int(seed), preset, items, variant=variant_items)
                    if spec not in seen:
                        seen.add(spec)
                        specs.append(spec)
    if not specs:
        raise SweepError("the grid is empty: no variant applies to the given methods and benchmarks")
    return specs


def _reads(algo: str):
    """Whether method ``algo`` reads an override's key (every non-``algo`` key; unknown code: all)."""
    try:
        from spread.training.config import method_reads
    except ImportError:
        return lambda key: True
    return lambda key: method_reads(algo, key)


def _check_names(benchmarks: list[str], algos: list[str], preset: str) -> None:
    from spread.benchmarks import BENCHMARK_NAMES

    for name in benchmarks:
        if name not in BENCHMARK_NAMES:
            raise SweepError(f"unknown benchmark {name!r}; choose from {', '.join(BENCHMARK_NAMES)}")
    try:
        from spread.training.config import PRESET_NAMES, algo_names
    except ImportError:  # the trainer is what runs the grid; without it only the names above are checked
        return
    known = algo_names()
    for name in algos:
        if name not in known:
            raise SweepError(f"unknown method {name!r}; choose from {', '.join(known)}")
    if preset not in PRESET_NAMES:
        raise SweepError(f"unknown preset {preset!r}; choose from {', '.join(PRESET_NAMES)}")


def load_grid_file(path: Path | str) -> dict[str, Any]:
    """Read a JSON or YAML grid file; keys are those of GRID_KEYS."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise SweepError(f"{path}: cannot read the grid file ({err.strerror or err})") from err
    except UnicodeDecodeError as err:
        raise SweepError(f"{path}: not a text file (not UTF-8 at byte {err.start})") from None
    if path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError as err:
            raise SweepError(
                f"{path}: YAML grid files need PyYAML (pip install pyyaml), or use JSON"
            ) from err
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise SweepError(f"{path}: not valid YAML ({' '.join(str(err).split())})") from err
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise SweepError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from err
        except RecursionError:
            raise SweepError(f"{path}: not a grid file (nested too deep)") from None
    if not isinstance(data, dict):
        raise SweepError(f"{path}: a grid file is a mapping with keys {', '.join(GRID_KEYS)}")
    unknown = set(data) - set(GRID_KEYS)
    if unknown:
        raise SweepError(f"{path}: unknown key(s) {sorted(unknown)}; valid keys: {', '.join(GRID_KEYS)}")
    return data


def grid_from_settings(settings: dict[str, Any]) -> list[RunSpec]:
    """Expand a grid given as a mapping (a grid file's content, merged with command-line flags)."""
    for key in ("benchmarks", "algos"):
        if key not in settings:
            raise SweepError(f"the grid needs {key!r} (a flag or a grid-file key)")
    overrides = settings.get("overrides", [])
    if not isinstance(overrides, list):
        raise SweepError("overrides must be a list of key=value strings")
    variants = [_variant(entry, i) for i, entry in enumerate(settings.get("variants") or [[]])]
    return expand_grid(
        _names(settings["benchmarks"], "benchmarks"),
        _names(settings["algos"], "algos"),
        _seeds(settings.get("seeds", [0])),
        preset=str(settings.get("preset", "quick")),
        overrides=overrides,
        variants=variants,
    )


# ---- bookkeeping --------------------------------------------------------------------------------


def run_state(spec: RunSpec, out: Path) -> str:
    """ "complete" (same request, results complete), "resume" (started), "new", or "conflict"."""
    run_dir = spec.run_dir(out)
    request_path, results_path = run_dir / REQUEST_FILE, run_dir / RESULTS_FILE
    if request_path.exists():
        try:
            recorded = json.loads(request_path.read_text())
        except json.JSONDecodeError:
            recorded = None
        if recorded != spec.request():
            return "conflict"
    if not results_path.exists():
        return "resume" if request_path.exists() else "new"
    try:
        results = read_results(results_path)
    except ResultsError:
        return "resume"  # a torn or damaged file; the trainer rebuilds it from its checkpoint
    same = all(getattr(results, k) == v for k, v in spec.request().items() if k != "overrides")
    if not same:
        return "conflict"
    return "complete" if results.complete else "resume"


# run_fn(spec, out, force): train ``spec`` into ``spec.run_dir(out)`` (OUT is the sweep's folder)
RunFn = Callable[[RunSpec, Path, bool], Any]

# where a sweep's runs share the first stages they would learn alike (spread/training/first_stage.py)
FIRST_STAGE_CACHE = "first_stages"


def demo_dir_for(spec: RunSpec, out: Path) -> Path:
    """The demo cache a run reads: one per benchmark and image size, shared by the whole sweep.

    (The trainer's own default is a cache beside each run folder, which would record the same
    demonstrations once per method and override set.)
    """
    from spread.benchmarks import demo_cache_name
    from spread.training.config import resolve_config

    given = [o.split("=", 1)[1] for o in spec.overrides if o.startswith("data.demo_dir=")]
    if given and given[-1]:
        return Path(given[-1]).expanduser()
    cfg = resolve_config(spec.benchmark, spec.algo, spec.seed, spec.preset, spec.overrides)
    root = Path(spec.demo_root) if spec.demo_root else Path(out) / "demos"
    return root.resolve() / demo_cache_name(spec.benchmark, cfg.data.image_size)


def trainer_overrides(spec: RunSpec, out: Path) -> tuple[str, ...]:
    kept = tuple(o for o in spec.overrides if not o.startswith("data.demo_dir="))
    return kept + (f"data.demo_dir={demo_dir_for(spec, out)}",)


def train_run(spec: RunSpec, out: Path, force: bool = False, first_stage_threads: int = 0) -> Any:
    """The default run function: the trainer, in this process (it resumes an interrupted run);
    ``first_stage_threads`` as the trainer's (bind it with functools.partial)."""
    from spread.training.trainer import run_training

    overrides = trainer_overrides(spec, out)
    return run_training(
        spec.benchmark,
        spec.algo,
        spec.seed,
        spec.run_dir(out),
        spec.preset,
        overrides,
        force,
        first_stage_cache=out / FIRST_STAGE_CACHE,
        first_stage_threads=first_stage_threads,
    )


def prepare_demos(specs: list[RunSpec], out: Path, log=print) -> None:
    """Record every demonstration the runs need, once, before any run starts.

    Parallel runs would otherwise race to record the same files.
    """
    from spread.benchmarks import get_benchmark
    from spread.data.demos import record_demos
    from spread.training.config import resolve_config

    needs: dict[tuple, int] = {}
    for spec in specs:
        cfg = resolve_config(spec.benchmark, spec.algo, spec.seed, spec.preset, spec.overrides)
        protocol = cfg.protocol
        key = (spec.benchmark, str(demo_dir_for(spec, out)), protocol.task_order, protocol.n_tasks)
        key += (cfg.data.image_size,)
        needs[key] = max(needs.get(key, 0), cfg.data.n_demos)
    for (benchmark, demo_dir, order, n_tasks, image_size), n_demos in needs.items():
        bench = get_benchmark(benchmark)
        tasks = list(bench.task_orders()[order])[: n_tasks or None]
        log(f"sweep: demos for {benchmark} ({len(tasks)} tasks x {n_demos}, {image_size} px) in {demo_dir}")
        # one process per task on the free cores: the files are the same as recorded in this process
        workers = min(len(tasks), usable_cores())
        record_demos(
            bench, Path(demo_dir), tasks=tasks, num_demos=n_demos, image_size=image_size,
            workers=workers if workers > 1 else 0,
        )  # fmt: skip


def _execute(spec: RunSpec, out: Path, force: bool, run_fn: RunFn, threads: int = 0) -> Outcome:
    """Run one spec, turning any exception into a failed outcome (so the grid goes on)."""
    run_dir = spec.run_dir(out)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / REQUEST_FILE).write_text(json.dumps(spec.request(), indent=2))
    if threads:
        import torch

        torch.set_num_threads(threads)  # keep to the CPUs the run declared
    start = time.perf_counter()
    try:
        run_fn(spec, out, force)
    except Exception as err:  # noqa: BLE001 - every failure is reported, none stops the sweep
        if getattr(err, "exit_status", None):  # a stop the user asked for (SIGINT / SIGTERM) ends the sweep
            raise
        detail = "".join(traceback.format_exception_only(type(err), err)).strip()
        tb = traceback.format_exc()
        (run_dir / "sweep_error.txt").write_text(tb)
        return Outcome(
            spec, "failed", time.perf_counter() - start, f"{detail} (traceback: {run_dir}/sweep_error.txt)"
        )
    results = run_dir / RESULTS_FILE
    try:
        status = read_results(results).status
    except ResultsError:
        status = None
    if status != "complete":
        return Outcome(spec, "failed", time.perf_counter() - start, f"finished without a complete {results}")
    return Outcome(spec, "complete", time.perf_counter() - start)


@dataclass
class SweepResult:
    outcomes: list[Outcome] = field(default_factory=list)

    def count(self, state: str) -> int:
        return sum(o.state == state for o in self.outcomes)

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.state == "failed"]


def plan(specs: list[RunSpec], out: Path, force: bool = False) -> tuple[list[RunSpec], list[Outcome]]:
    """Split the grid into runs to do and outcomes known already (skipped or conflicting)."""
    todo, known = [], []
    for spec in specs:
        state = "new" if force else run_state(spec, out)
        if state == "complete":
            known.append(Outcome(spec, "skipped"))
        elif state == "conflict":
            known.append(
                Outcome(
                    spec, "failed", error=f"{spec.run_dir(out)} holds a run of another request; use --force"
                )
            )
        else:
            todo.append(spec)
    return todo, known


def run_sequential(specs, out, force=False, run_fn: RunFn = train_run, log=print) -> SweepResult:
    todo, known = plan(specs, out, force)
    result = SweepResult(outcomes=list(known))
    _log_plan(log, specs, todo, known)
    for i, spec in enumerate(todo, 1):
        log(f"[{i}/{len(todo)}] running {spec.name}")
        outcome = _execute(spec, out, force, run_fn)
        result.outcomes.append(outcome)
        _log_outcome(log, outcome, i, len(todo))
    return result


def run_processes(
    specs, out, force=False, run_fn: RunFn = train_run, log=print, workers: int = 0
) -> SweepResult:
    """The grid in ``workers`` processes of this machine (default: one per core), each run at one
    torch thread: on the 2-core machine two 1-thread runs train 1.9-2.0x as many steps as one run
    at two threads, which gives 0.95-1.4x (benchmarks/bench_threads.py). Runs that share a first
    stage wait for the one that trains it (spread/training/first_stage.py)."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    todo, known = plan(specs, out, force)
    result = SweepResult(outcomes=list(known))
    _log_plan(log, specs, todo, known)
    if not todo:
        return result
    workers = min(len(todo), workers or usable_cores())
    log(f"sweep: {workers} processes of 1 torch thread each")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        pending = {pool.submit(_execute, spec, Path(out).resolve(), force, run_fn, 1): spec for spec in todo}
        done = 0
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                spec = pending.pop(future)
                try:
                    outcome = future.result()
                except BrokenProcessPool as err:  # a worker died (killed, out of memory): its run failed
                    outcome = Outcome(spec, "failed", error=f"its worker process died: {err}")
                done += 1
                result.outcomes.append(outcome)
                _log_outcome(log, outcome, done, len(todo))
    finally:
        # a stop the user asked for ends the sweep: queued runs are dropped, running ones checkpoint
        pool.shutdown(wait=True, cancel_futures=True)
    return result


def run_ray(
    specs,
    out,
    force=False,
    run_fn: RunFn = train_run,
    log=print,
    address=None,
    cpus_per_run=1.0,
    gpus_per_run=0.0,
) -> SweepResult:
    import ray

    todo, known = plan(specs, out, force)
    result = SweepResult(outcomes=list(known))
    _log_plan(log, specs, todo, known)
    if not todo:
        return result
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=True, configure_logging=False)
    try:
        task = ray.remote(_execute).options(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)
        threads = max(1, int(cpus_per_run))
        pending = {task.remote(spec, Path(out).resolve(), force, run_fn, threads): spec for spec in todo}
        done = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            spec = pending.pop(ready[0])
            try:
                outcome = ray.get(ready[0])
            except Exception as err:  # noqa: BLE001 - a crashed worker is one failed run
                outcome = Outcome(spec, "failed", error=f"Ray task failed: {type(err).__name__}: {err}")
            done += 1
            result.outcomes.append(outcome)
            _log_outcome(log, outcome, done, len(todo))
    finally:
        if started_here:
            ray.shutdown()
    return result


def _log_plan(log, specs, todo, known) -> None:
    skipped = sum(o.state == "skipped" for o in known)
    log(f"sweep: {len(specs)} runs in the grid, {skipped} already complete, {len(todo)} to run")
    for outcome in known:
        if outcome.state == "failed":
            log(f"  cannot run {outcome.spec.name}: {outcome.error}")


def _log_outcome(log, outcome: Outcome, i: int, n: int) -> None:
    text = f"[{i}/{n}] {outcome.state} {outcome.spec.name} ({outcome.seconds:.0f} s)"
    log(text + (f": {outcome.error}" if outcome.error else ""))


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


BACKENDS = ("ray", "processes", "sequential")


def run_sweep(
    specs: list[RunSpec],
    out: Path | str,
    backend: str = "auto",
    force: bool = False,
    run_fn: RunFn = train_run,
    report: bool = True,
    log=print,
    prepare: bool | None = None,
    workers: int = 0,
    **ray_options,
) -> SweepResult:
    """Run the grid with the chosen backend ("auto" = Ray when installed), then the report.

    ``prepare`` records the demonstrations first (default: when ``run_fn`` is the trainer);
    ``workers``: the processes of the "processes" backend (0 = one per core).
    """
    out = Path(out)
    if backend == "auto":
        backend = "ray" if ray_available() else "sequential"
    if backend not in BACKENDS:
        raise SweepError(f"unknown backend {backend!r}; choose from auto, {', '.join(BACKENDS)}")
    if workers < 0:
        raise SweepError(f"workers={workers}: give a number of processes, or 0 for one per core")
    if backend == "ray" and not ray_available():
        raise SweepError('--backend ray needs Ray: pip install ".[ray]" (or use --backend sequential)')
    if prepare if prepare is not None else run_fn is train_run:
        todo, _ = plan(specs, out, force)
        if todo:
            prepare_demos(todo, out, log)
    if backend == "ray":
        result = run_ray(specs, out, force, run_fn, log, **ray_options)
    elif backend == "processes":
        result = run_processes(specs, out, force, run_fn, log, workers)
    else:
        result = run_sequential(specs, out, force, run_fn, log)
    log(
        f"sweep done: {result.count('complete')} run, {result.count('skipped')} skipped (already complete), "
        f"{result.count('failed')} failed"
    )
    for outcome in result.failed:
        log(f"  FAILED {outcome.spec.name}: {outcome.error}")
    if report and result.count("complete") + result.count("skipped"):
        from spread.report import build_report

        finished = [o.spec.run_dir(out) for o in result.outcomes if o.state != "failed"]
        built = build_report(finished, out / "report")
        log(built.text_tables())
        log(f"report written to {built.index}")
    return result
