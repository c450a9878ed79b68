"""`spread eval POLICY`: evaluate a saved policy on any benchmark and write OUT/eval.json.

    spread eval runs/er0 --benchmark tabletop_object --init-states heldout --workers 4 --videos

POLICY is a run folder (its last saved policy) or one of its ``policies/stage_<k>`` folders. The
episodes are the trainer's (``spread.evaluation.evaluate``: LIBERO's budget, settle steps and
success rule; worker processes stepped in lockstep), and so are the task embedding (the run's
text encoder and ``policy.text_norm``), the image size and, for a task of the run's stream, the
seed: on the official init states, a task's rate is the run's success-matrix entry for that stage.
docs/data_and_evaluation.md ("spread eval") describes the options and eval.json.
"""

from __future__ import annotations

import argparse
import copy
import re
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spread.evaluation.records import (
    EVAL_FILE,
    EVAL_SCHEMA_VERSION,
    EvalFileError,
    read_eval,
    same_evaluation,
    write_eval,
)
from spread.results import ResultsError, is_index, read_results

# derived_seed's stream for tasks outside the run's stream (the trainer's: 1 selection, 2 matrix)
OTHER_TASK_STREAM = 3


class EvalError(ValueError):
    """A policy, run folder or request `spread eval` cannot evaluate; the message says why."""


class PolicyMismatchError(EvalError):
    """The policy's inputs do not fit the benchmark: observation shapes or language-embedding size."""


class EvalWarning(UserWarning):
    """A filmed replay whose outcome differs from the evaluated episode's."""


def parse_ids(text: str) -> list[int]:
    """``"3"``, ``"0-9"`` (inclusive) or ``"0,2,5-7"`` -> sorted distinct non-negative integers."""
    ids: set[int] = set()
    for part in text.split(","):
        first, _, last = part.strip().partition("-")
        try:
            lo, hi = int(first), int(last or first)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected N, N-M or a comma list of them") from None
        if lo < 0 or hi < lo:
            raise argparse.ArgumentTypeError(
                f"{text!r}: {part.strip()!r} is not a range N-M with 0 <= N <= M"
            )
        ids.update(range(lo, hi + 1))
    return sorted(ids)


def _init_states_arg(text: str) -> str | list[int]:
    return text if text in ("official", "heldout") else parse_ids(text)


def _at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:  # argparse would name the type function ("invalid _positive value")
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}; got {value}")
    return value


def _positive(text: str) -> int:
    return _at_least(text, 1)


def _non_negative(text: str) -> int:
    return _at_least(text, 0)


def _device(text: str) -> str:
    """The config's device.device rule: auto, cpu, cuda or cuda:N (torch.device's error: a traceback)."""
    if text in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:\d+", text):
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: choose from auto, cpu, cuda, cuda:N")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "policy", type=Path, metavar="POLICY",
        help="a run folder, its policies/stage_<k>, or a policy folder (RUN/policy) copied anywhere",
    )  # fmt: skip
    parser.add_argument("--benchmark", help="benchmark to evaluate on (default: the run's)")
    parser.add_argument(
        "--tasks",
        type=parse_ids,
        help="benchmark task indices, e.g. 0-9 or 0,3 (default: the tasks the run had learnt by that "
        "stage on its benchmark, every task on another)",
    )
    parser.add_argument(
        "--init-states",
        type=_init_states_arg,
        default="official",
        metavar="official|heldout|N-M",
        help="official: the run's test states (0..episodes-1); heldout: states neither its tests nor its "
        "model selection used (the last ones); N-M: these ids",
    )
    parser.add_argument(
        "--episodes", type=_positive, help="episodes per task (default: the run's eval.n_episodes)"
    )
    parser.add_argument(
        "--workers",
        type=_non_negative,
        help="env worker processes (default: the run's eval.n_envs; 0 = in process)",
    )
    parser.add_argument(
        "--max-steps",
        type=_positive,
        help="policy steps per episode (default: the run's eval.max_steps on its benchmark, else the "
        "benchmark's horizon)",
    )
    parser.add_argument("--videos", action="store_true", help="one mp4 per task of a success and a failure")
    parser.add_argument(
        "--device", type=_device, default="cpu", help="torch device of the policy: cpu, cuda, cuda:N, auto"
    )
    parser.add_argument(
        "--threads",
        type=_positive,
        default=1,
        help="torch CPU threads of the policy (default 1: the env workers take the other cores; torch's "
        "default of one per core took 122 s instead of 15 for 10 episodes beside two training runs)",
    )
    parser.add_argument("--out", type=Path, help="folder for eval.json (default: RUN/eval/<benchmark>_...)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


# ----------------------------------------------------------------------------------- the saved policy


@dataclass
class SavedPolicy:
    folder: Path  # policies/stage_<k>, or a policy folder that stands alone
    run_dir: Path  # the run (for a policy folder: the folder itself)
    stage: int
    pretrained: Any = None  # a PretrainedPolicy, for a folder that stands alone


NEEDS_RUN = (
    "the task embedding must be computed as the policy's training run did, from the run's config.json "
    "(policy.text_encoder, policy.text_norm); give a run folder or its policies/stage_<k>"
)


def locate_policy(path: Path) -> SavedPolicy:
    """The policy folder, run folder and stage POLICY names (a run folder: its last saved stage)."""
    from spread.models.pretrained import PretrainedPolicy, is_policy_folder
    from spread.training.checkpoint import saved_policy_stages, stage_policy_dir

    path = Path(path)
    if not path.is_dir():
        raise EvalError(f"{path}: no such folder; POLICY is a run folder or its policies/stage_<k>")
    if is_policy_folder(path):  # RUN/policy/, copied anywhere: it carries its run's config and stream
        pretrained = PretrainedPolicy.from_pretrained(path)
        stages = (pretrained.meta.get("training") or {}).get("stages") or []
        return SavedPolicy(path, path, len(stages) - 1, pretrained)
    if (path / "model.safetensors").is_file():
        run_dir, stage = path.parent.parent, path.name.removeprefix("stage_")
        if path.parent.name != "policies" or not stage.isdigit() or not (run_dir / "config.json").is_file():
            raise EvalError(f"{path}: no run config found next to this policy; {NEEDS_RUN}")
        return SavedPolicy(path, run_dir, int(stage))
    stages = saved_policy_stages(path)
    if not stages:
        raise EvalError(f"{path} holds no saved policy (policies/stage_<k>/model.safetensors)")
    if not (path / "config.json").is_file():
        raise EvalError(f"{path}/config.json is missing; {NEEDS_RUN}")
    return SavedPolicy(stage_policy_dir(path, stages[-1]), path, stages[-1])


def _read_results(run_dir: Path) -> dict:
    """The run's results.json as the report reads it (schema and digest checked), plus its stages."""
    path = run_dir / "results.json"
    try:
        results = read_results(path).raw
    except ResultsError as exc:
        raise EvalError(f"{exc}; the run's task stream is read from it") from None
    order, stages = results["task_order"], results.get("stages")
    if not isinstance(stages, list) or not all(
        isinstance(stage, list) and all(is_index(p) and p < len(order) for p in stage) for stage in stages
    ):
        raise EvalError(f"{path}: stages must be lists of positions in task_order, got {stages!r}")
    return results


# ----------------------------------------------------------------------------------- what to evaluate


def heldout_init_ids(cfg, bench, task: int, n: int) -> list[int]:
    """The last ``n`` init states that neither the run's tests nor its model selection started from."""
    from spread.training.seeding import eval_init_ids

    used = set(eval_init_ids(cfg, bench, task, selection=False))
    used |= set(eval_init_ids(cfg, bench, task, selection=True))
    free = [i for i in range(len(bench.init_states(task))) if i not in used]
    if n > len(free):
        raise EvalError(
            f"{bench.name} task {task} has {len(free)} init states its run neither tested nor selected on "
            f"(of {len(bench.init_states(task))}); ask for --episodes {len(free)} or fewer"
        )
    return free[-n:]


def init_ids_for(cfg, bench, task: int, mode, n: int) -> list[int]:
    """The init-state ids of ``--init-states mode`` for ``task``: official, heldout or explicit ids."""
    from spread.training.seeding import eval_init_ids

    if mode == "heldout":
        return heldout_init_ids(cfg, bench, task, n)
    if mode == "official":
        wanted = copy.deepcopy(cfg)
        wanted.eval.n_episodes = n  # the trainer's test states, as many as asked
        ids = eval_init_ids(wanted, bench, task, selection=False)
    else:
        ids = list(mode)
    n_init = len(bench.init_states(task))
    if max(ids) >= n_init:
        raise EvalError(
            f"{bench.name} task {task} has init states 0..{n_init - 1}; asked for up to {max(ids)}"
        )
    return ids


def task_seed(run_seed: int, stage: int, position: int | None, task: int) -> int:
    """The trainer's success-matrix seed for a task of the run's stream; a stream of its own otherwise."""
    from spread.training.seeding import derived_seed, matrix_eval_seed

    if position is not None:
        return matrix_eval_seed(run_seed, position, stage)
    return derived_seed(run_seed, task, OTHER_TASK_STREAM, stage)


def embeddings_for(cfg, bench, tasks: list[int], run_order: list[int] | None) -> dict:
    """task -> the policy's ``task_emb``, as the run computed it (``models.text.task_embeddings``).

    The run's own stream is embedded in one call, as the trainer does, so the vectors are the
    trainer's to the bit (an encoder's batch can round differently from single sentences).
    """
    from spread.models.text import task_embeddings

    out = {}
    if run_order:
        out = dict(zip(run_order, task_embeddings(cfg, bench, run_order)))
    others = [k for k in tasks if k not in out]
    if others:
        out.update(zip(others, task_embeddings(cfg, bench, others)))
    return {k: out[k] for k in tasks}


def _shape(shape: tuple) -> str:
    return "x".join(str(d) for d in shape)


def check_fits(policy_config, bench, task: int, image_size: int, text_dim: int, cfg, keep_env=False) -> None:
    """Raise ``PolicyMismatchError`` naming every input of the policy the benchmark gives another shape.

    ``keep_env``: leave the env in ``evaluate``'s in-process cache, for an evaluation without
    workers to start on (a LIBERO env takes seconds to build).
    """
    from spread.evaluation.rollout import local_env

    size = policy_config.image_size
    wanted = {
        "agentview_rgb": (size, size, 3),
        "eye_in_hand_rgb": (size, size, 3),
        "joint_states": (policy_config.joint_dim,),
        "gripper_states": (policy_config.gripper_dim,),
    }
    env, cached = (
        local_env(bench, task, image_size, {})
        if keep_env
        else (bench.make_env(task, image_size=image_size), False)
    )
    try:
        spaces = {key: tuple(space.shape) for key, space in env.observation_space.spaces.items()}
    finally:
        if not cached:
            env.close()
    diffs = [f"it has no {key} observation" for key in wanted if key not in spaces]
    differing: dict[tuple, list[str]] = {}  # (there, wanted) -> keys, so both cameras read as one
    for key, shape in wanted.items():
        if key in spaces and spaces[key] != shape:
            differing.setdefault((spaces[key], shape), []).append(key)
    for (there, shape), keys in differing.items():
        where = f" at the run's data.image_size={image_size}" if keys[0].endswith("_rgb") else ""
        verb = "are" if len(keys) > 1 else "is"
        diffs.append(f"{' and '.join(keys)} {verb} {_shape(there)}{where}, the policy takes {_shape(shape)}")
    if text_dim != policy_config.text_dim:
        diffs.append(
            f"the language embedding ({cfg.policy.text_encoder}) has {text_dim} values, the policy takes "
            f"{policy_config.text_dim}"
        )
    if diffs:
        raise PolicyMismatchError(
            f"the policy (trained on {cfg.benchmark}) does not fit {bench.name}: {'; '.join(diffs)}"
        )


# ----------------------------------------------------------------------------------- rollouts


class _CountEpisodes:
    """A ``policy_fn`` that ticks ``bar`` when an episode leaves the lockstep batch (it has ended)."""

    def __init__(self, runner, bar):
        self.runner, self.bar = runner, bar
        self.running: set[int] = set()

    def reset(self) -> None:
        self.runner.reset()
        self.running = set()

    def __call__(self, obs_batch: dict):
        now = {int(e) for e in obs_batch["episode"]}
        self.bar.update(len(self.running - now))
        self.running = now
        return self.runner(obs_batch)


def _film(runner, bench, task: int, result, seed: int, settings: dict, folder: Path, out: Path) -> list:
    """Replay one success and one failure with their frames (the same episodes: per-episode seeds)."""
    from spread.evaluation import save_video
    from spread.evaluation.policy_runner import evaluate_seeded
    from spread.evaluation.video import VIDEO_SIZE

    picks = []
    for wanted in (True, False):
        episode = next((e for e, s in enumerate(result.successes) if s == wanted), None)
        if episode is not None:
            picks.append((wanted, result.init_state_ids[episode]))
    if not picks:
        return []
    ids = [init_id for _, init_id in picks]
    workers = min(settings["n_workers"], len(ids))
    replay = evaluate_seeded(
        runner, bench, task, ids, seed, **{**settings, "n_workers": workers},
        video_episodes=range(len(ids)), video_size=VIDEO_SIZE,
    )  # fmt: skip
    films = []
    for episode, (wanted, init_id) in enumerate(picks):
        outcome = "success" if replay.successes[episode] else "failure"
        if replay.successes[episode] != wanted:  # a batched forward pass can round differently
            warnings.warn(
                f"task {task}, init state {init_id}: the filmed replay ended in {outcome}, the evaluated "
                "episode did not",
                EvalWarning,
                stacklevel=2,
            )
        path = save_video(replay.videos[episode], folder / f"task{task}_{outcome}_init{init_id}.mp4")
        films.append({"outcome": outcome, "init_state": init_id, "file": str(path.relative_to(out))})
    return films


# ----------------------------------------------------------------------------------- the command


@dataclass
class Plan:
    """What one `spread eval` evaluates, decided before any env or policy is built."""

    saved: SavedPolicy
    cfg: Any  # the run's RunConfig
    results: dict  # the run's results.json
    bench: Any
    tasks: list[int]
    init_ids: dict[int, list[int]]
    positions: dict[int, int | None]  # task -> its position in the run's stream (None: not in it)
    label: str  # official | heldout | ids<N>-<M>
    max_steps: int
    n_workers: int


def _pretrained_run(saved: SavedPolicy) -> tuple[Any, dict]:
    """The run config and the stream of a policy folder that stands alone (its config.json's
    ``training``), validated as a run folder's are."""
    from spread.training.config import ConfigError, from_dict, validate

    training = saved.pretrained.meta.get("training") or {}
    path = saved.folder / "config.json"
    if not isinstance(training.get("config"), dict) or not training.get("stages"):
        raise EvalError(
            f"{path} names no training run (training.config, training.stages); use it from Python"
        )
    try:
        cfg = from_dict(training["config"])
        validate(cfg)
    except (ConfigError, TypeError, ValueError) as exc:
        raise EvalError(f"{path}: training.config: {exc}") from None
    if cfg.benchmark != saved.pretrained.benchmark:
        raise EvalError(f"{path}: trained on {cfg.benchmark} but saved for {saved.pretrained.benchmark}")
    return cfg, {key: training.get(key) for key in ("task_order", "stages", "success_matrix")}


def plan_evaluation(args: argparse.Namespace) -> Plan:
    from spread.algos import build_method
    from spread.benchmarks import BENCHMARK_NAMES, get_benchmark
    from spread.training.config import load_run_config

    saved = locate_policy(args.policy)
    if saved.pretrained is None:
        cfg = load_run_config(saved.run_dir)  # validated: a hand-edited value is refused here, in one line
        results = _read_results(saved.run_dir)
    else:
        cfg, results = _pretrained_run(saved)
    if build_method(cfg.algo).adapts_policy_per_task:
        raise EvalError(
            f"{cfg.algo.name} evaluates each task with its own version of the policy (PackNet: a weight "
            "mask), which the saved policy does not hold"
        )
    name = args.benchmark or cfg.benchmark
    if name not in BENCHMARK_NAMES:
        raise EvalError(f"unknown benchmark {name!r}; choose from {', '.join(BENCHMARK_NAMES)}")
    bench = get_benchmark(name)
    own = name == cfg.benchmark
    order, stages = list(results["task_order"]), results["stages"]
    if saved.stage >= len(stages):
        raise EvalError(f"{saved.folder}: the run has stages 0..{len(stages) - 1}")
    learnt = [order[p] for stage in stages[: saved.stage + 1] for p in stage]
    tasks = args.tasks if args.tasks is not None else (learnt if own else list(range(bench.n_tasks)))
    bad = [k for k in tasks if k >= bench.n_tasks]
    if bad:
        raise EvalError(f"{name} has tasks 0..{bench.n_tasks - 1}; --tasks asked for {bad}")
    explicit = isinstance(args.init_states, list)
    if explicit and args.episodes is not None:
        raise EvalError("--episodes goes with --init-states official or heldout; N-M names the states itself")
    n_episodes = args.episodes or cfg.eval.n_episodes
    return Plan(
        saved=saved,
        cfg=cfg,
        results=results,
        bench=bench,
        tasks=tasks,
        init_ids={k: init_ids_for(cfg, bench, k, args.init_states, n_episodes) for k in tasks},
        positions={k: order.index(k) if own and k in order else None for k in tasks},
        label=f"ids{min(args.init_states)}-{max(args.init_states)}" if explicit else args.init_states,
        max_steps=args.max_steps or (cfg.eval.max_steps if own else 0) or bench.max_steps,
        n_workers=cfg.eval.n_envs if args.workers is None else args.workers,
    )


def matrix_success(plan: Plan, task: int) -> float | None:
    """The run's success-matrix entry for this very evaluation (same states, seed, horizon), if any."""
    from spread.results import matrix_entry_after_stage
    from spread.training.seeding import eval_init_ids

    cfg, bench = plan.cfg, plan.bench
    if plan.init_ids[task] != eval_init_ids(cfg, bench, task, False):
        return None
    if plan.max_steps != (cfg.eval.max_steps or bench.max_steps):
        return None
    return matrix_entry_after_stage(plan.results, plan.saved.stage, plan.positions[task])


def _planned(entry: dict) -> tuple:
    return entry["index"], entry["seed"], list(entry["init_state_ids"])


def tasks_done_before(path: Path, record: dict, planned: list[tuple]) -> list[dict]:
    """The tasks an earlier run of this same evaluation already wrote into ``path`` (an interrupted
    run resumes after them; a finished one is all of them). Another evaluation there is refused:
    overwriting it would lose it."""
    if not path.exists():
        return []
    try:
        earlier = read_eval(path)
    except EvalFileError as exc:
        raise EvalError(f"{exc}; delete it or give another --out") from None
    done = earlier.tasks
    differs = same_evaluation(earlier, record)
    if not differs and [_planned(t) for t in done] != planned[: len(done)]:
        differs = ["tasks, seeds or init states"]
    if differs:
        raise EvalError(
            f"{path} holds another evaluation (it differs in {', '.join(differs)}); "
            "give another --out or delete it"
        )
    return done


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from spread.algos import build_method
    from spread.evaluation import PolicyRunner, close_shared_pool
    from spread.evaluation.policy_runner import evaluate_seeded
    from spread.files import check_folder, sha256_file
    from spread.signals import StopNow
    from spread.training.checkpoint import load_policy
    from spread.training.run_lock import RunLock
    from spread.training.runtime import resolve_device, versions

    started = time.perf_counter()
    plan = plan_evaluation(args)
    torch.set_num_threads(args.threads)
    cfg, bench, saved = plan.cfg, plan.bench, plan.saved
    out = args.out or saved.run_dir / "eval" / f"{bench.name}_stage{saved.stage}_{plan.label}"
    check_folder(out)
    own_order = plan.results["task_order"] if bench.name == cfg.benchmark else None
    if saved.pretrained is not None and own_order is not None:  # the folder's own rows, no encoder
        embeddings = {k: saved.pretrained.embedding(k) for k in plan.tasks}
    else:
        embeddings = embeddings_for(cfg, bench, plan.tasks, own_order)
    device_cfg = copy.deepcopy(cfg)
    device_cfg.device.device = args.device
    device = resolve_device(device_cfg)
    if saved.pretrained is not None:
        policy = saved.pretrained.policy.to(device)
    else:  # the policy the run's method acts with (BUDS, LOTUS: their hierarchical policy)
        policy = load_policy(saved.folder, device, build_method(cfg.algo))
    text_dim = int(embeddings[plan.tasks[0]].shape[-1])
    lock = RunLock(out)
    written = 0  # tasks in OUT/eval.json, read by what a stop by a signal says was kept

    def kept() -> str:
        if not written:
            return "no task had finished, so nothing was kept; the same command starts the evaluation again"
        return (
            f"the {written} finished task(s) are in {out / EVAL_FILE}; the same command resumes "
            "with the next task"
        )

    stop = StopNow(kept)
    try:
        stop.__enter__()  # a signal raises where the evaluation is: the finally below still runs
        check_fits(
            policy.config,
            bench,
            plan.tasks[0],
            cfg.data.image_size,
            text_dim,
            cfg,
            keep_env=plan.n_workers == 0,
        )
        lock.acquire()  # a second `spread eval` into OUT stops at once, with the holder named
        settings = {
            "n_workers": plan.n_workers,
            "image_size": cfg.data.image_size,
            "max_steps": plan.max_steps,
        }
        record = {
            "schema_version": EVAL_SCHEMA_VERSION,
            "status": "running",
            "benchmark": bench.name,
            "policy": str(saved.folder.resolve()),
            "policy_sha256": sha256_file(saved.folder / "model.safetensors"),
            "run_dir": str(saved.run_dir.resolve()),
            "run_benchmark": cfg.benchmark,
            "algo": cfg.algo.name,
            "run_seed": cfg.seed,
            "stage": saved.stage,
            "init_states": plan.label,
            "max_steps": plan.max_steps,
            "settle_steps": int(bench.settle_steps),
            "image_size": cfg.data.image_size,
            "workers": plan.n_workers,
            "device": str(device),
            "text_encoder": cfg.policy.text_encoder,
            "text_norm": cfg.policy.text_norm,
            "policy_config": policy.config.to_dict(),
            "run_config": cfg.to_dict(),
            "tasks": [],
            "success_rate": None,
            "versions": versions(),
        }
        seeds = {k: task_seed(cfg.seed, saved.stage, plan.positions[k], k) for k in plan.tasks}
        planned = [(k, seeds[k], plan.init_ids[k]) for k in plan.tasks]
        record["tasks"] = tasks_done_before(out / EVAL_FILE, record, planned)
        record["tasks_resumed"] = written = len(record["tasks"])  # by an earlier, interrupted run
        if record["tasks"] and not args.no_progress:
            done = f"{len(record['tasks'])} of {len(planned)} task(s) already evaluated"
            print(f"resuming {out / EVAL_FILE}: {done}", file=sys.stderr)
        for task in plan.tasks[len(record["tasks"]) :]:
            ids, position, seed = plan.init_ids[task], plan.positions[task], seeds[task]
            runner = PolicyRunner(policy, embeddings[task], policy.config.seq_len, device, seed=seed)
            language = bench.task(task).language
            bar = tqdm(total=len(ids), desc=f"task {task}", unit="ep", leave=False, disable=args.no_progress)
            with bar:
                result = evaluate_seeded(_CountEpisodes(runner, bar), bench, task, ids, seed, **settings)
                bar.update(bar.total - bar.n)
            entry = {
                "index": task,
                "name": bench.task(task).name,
                "language": language,
                "position": position,
                "seed": seed,
                "init_state_ids": ids,
                "successes": [bool(s) for s in result.successes],
                "lengths": [int(n) for n in result.lengths],
                "success_rate": result.success_rate,
                "matrix_success": matrix_success(plan, task),
                "wall_s": round(result.wall_s, 3),
            }
            if args.videos:
                entry["videos"] = _film(runner, bench, task, result, seed, settings, out / "videos", out)
            record["tasks"].append(entry)
            write_eval(out / EVAL_FILE, record)  # a task at a time: a stopped run keeps them
            written = len(record["tasks"])
            if not args.no_progress:
                done = f"{sum(result.successes)}/{len(ids)} in {result.wall_s:.0f} s"
                tqdm.write(f"  task {task} ({language!r}): {done}", file=sys.stderr)
        record["status"] = "complete"
        record["success_rate"] = float(np.mean([t["success_rate"] for t in record["tasks"]]))
        record["wall_s"] = round(time.perf_counter() - started, 3)  # this run's (tasks_resumed: not in it)
        write_eval(out / EVAL_FILE, record)
    finally:
        stop.__exit__()
        close_shared_pool()  # the workers, and the in-process env check_fits may have left
        lock.release()
    print(
        f"{cfg.algo.name} stage {saved.stage} on {bench.name} ({plan.label} init states): success "
        f"{record['success_rate']:.3f} over {len(plan.tasks)} task(s) -> {out / EVAL_FILE}"
    )
    return 0
