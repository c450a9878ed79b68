"""The scripts under experiments/ run on real (smoke) run folders and say what they measured."""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from spread.integrity import digest_matches, signed
from spread.report.runs import load_runs
from spread.sweep import RunSpec, run_state
from spread.training import run_training

torch.set_num_threads(1)
EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """Smoke runs laid out as `spread sweep` writes them: OUT/<benchmark>/<algo>/seed0."""
    out = tmp_path_factory.mktemp("grid")
    demos = tmp_path_factory.mktemp("demos")
    for algo in ("sequential", "er", "spread"):
        run_dir = out / "tabletop_object" / algo / "seed0"
        run_training("tabletop_object", algo, 0, run_dir, "smoke", [f"data.demo_dir={demos}"])
    return out


def test_check_validation_lists_every_method_and_each_criterion(grid):
    lines, ok = load_script("check_validation").check(grid)
    text = "\n".join(lines)
    rows = [line.split(" | ")[0] for line in lines if line.startswith("| ") and "| 1 |" in line]
    assert rows == ["| Sequential", "| ER", "| SPREAD"]  # the paper's names, in its order
    assert "freshly learned tasks succeed" in text and "Sequential forgets" in text
    assert "ER forgets less than Sequential" in text and "SPREAD forgets less than Sequential" in text
    assert "SPREAD − ER" in text
    assert "±" not in text and "-0.0" not in text  # one seed: no standard error, and no signed zero
    assert ok == all("- [x]" in line for line in lines if line.startswith("- ["))


def test_check_validation_gives_the_selection_score_beside_c_kk(grid):
    script = load_script("check_validation")
    results = json.loads((grid / "tabletop_object" / "sequential" / "seed0" / "results.json").read_text())
    selected = np.mean([max(curve) for curve in results["curves"]])
    fresh = np.mean([row[k] for k, row in enumerate(results["success_matrix"])])
    row = next(line for line in script.check(grid)[0] if line.startswith("| Sequential |"))
    assert row.startswith(f"| Sequential | 1 | {100 * fresh:.1f} | {100 * selected:.1f} |")


def test_check_validation_lists_each_run_under_its_suite(grid, tmp_path):
    script = load_script("check_validation")
    results = json.loads((grid / "tabletop_object" / "er" / "seed0" / "results.json").read_text())
    matrix, curves = results["success_matrix"], results["curves"]
    row = next(line for line in script.check(grid)[0] if line.startswith("| ER | 0 |"))
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[2] == ", ".join(f"{matrix[k][k]:.2f}" for k in range(len(matrix)))
    assert cells[3] == ", ".join(f"{max(c):.2f}" for c in curves)
    assert cells[4] == ", ".join(f"{v:.2f}" for v in matrix[-1])
    assert cells[6:] == [f"{results['metrics'][m]:.2f}" for m in ("fwt", "nbt", "auc")]
    # --out keeps the runs folder as it was (an archive in the repository stays untouched)
    before = sorted(p.relative_to(grid) for p in grid.rglob("*"))
    out = tmp_path / "check"
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "check_validation.py"), str(grid), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode in (0, 1) and (out / "validation.md").is_file(), result.stderr
    assert sorted(p.relative_to(grid) for p in grid.rglob("*")) == before
    missing = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "check_validation.py"), str(tmp_path / "nowhere")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 2 and "is not a folder" in missing.stderr
    # --seeds keeps only those seeds' runs: the smoke grid has seed 0 alone
    assert script.check(grid, [0])[0][0] == "# Pipeline validation (seeds 0)"
    assert script.check(grid, [5]) == ([f"no runs of seeds [5] in {grid}"], False)


def probe(run_dir, *flags):
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "probe_policy.py"), str(run_dir), "1", "--episodes", "1", *flags],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_probe_policy_refuses_a_hierarchical_policy_in_one_line(tmp_path):
    """LOTUS and BUDS act through sub-skills and a meta-controller: the probe's ResNet-T readings
    (and a checkpoint's flat policy) would describe a policy that never acted."""
    from spread.training import resolve_config

    run_dir = tmp_path / "lotus"
    (run_dir / "policies" / "stage_1").mkdir(parents=True)
    cfg = resolve_config("tabletop_object", "lotus", 0, "smoke", [])
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    (run_dir / "results.json").write_text(json.dumps({"benchmark": "tabletop_object"}))
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "probe_policy.py"), str(run_dir), "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "acts through a hierarchical policy" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_swap_prints_a_scene_by_instruction_table(grid):
    out = probe(grid / "tabletop_object" / "er" / "seed0", "--swap")
    rows = [line for line in out.splitlines() if line.startswith("task ")]
    assert len(rows) == 2 and all(len(row.split("|")) == 3 for row in rows)
    assert "policy.text_norm=none" in out  # the smoke preset keeps the raw embeddings


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_reevaluates_every_learnt_task_with_several_seeds(grid):
    out = probe(grid / "tabletop_object" / "sequential" / "seed0", "--seeds", "2")
    rows = [line for line in out.splitlines() if line.startswith("task ")]
    assert [row.split(":")[0] for row in rows] == ["task 0", "task 1"]
    assert all("over 2 seeds" in row for row in rows)


def copy_run(grid, method, tmp_path, **changes):
    """A copy of a smoke run whose results.json has ``changes`` applied (the policies are the same)."""
    run_dir = tmp_path / method
    shutil.copytree(grid / "tabletop_object" / method / "seed0", run_dir)
    results = json.loads((run_dir / "results.json").read_text())
    results.update(changes)
    (run_dir / "results.json").write_text(json.dumps(signed(results)))  # as a run writes it
    return run_dir, results


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_reproduce_replays_the_success_matrix_row_and_the_selection(grid, tmp_path):
    run_dir, results = copy_run(grid, "sequential", tmp_path)
    out = probe(run_dir, "--reproduce")
    lines = [line for line in out.splitlines() if "recorded" in line]
    row = results["success_matrix"][1]
    assert lines[:2] == [
        f"success matrix [1][{k}]: recorded {row[k]:.2f}, replayed {row[k]:.2f}" for k in range(2)
    ]
    assert lines[2].startswith(f"selection of task 1 at epoch {results['best_epochs'][1]}: recorded")
    # a recorded entry the saved policy does not give back is flagged, and the exit status says so
    tampered = [row[:] for row in results["success_matrix"]]
    tampered[1][0] = 1.0 - tampered[1][0]
    run_dir, _ = copy_run(grid, "sequential", tmp_path / "tampered", success_matrix=tampered)
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "probe_policy.py"), str(run_dir), "1", "--reproduce"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 1 and "[1][0]" in result.stdout and "DIFFERENT" in result.stdout


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_bn_draws_replays_the_selection_under_redrawn_statistics(grid, tmp_path):
    run_dir, results = copy_run(grid, "sequential", tmp_path)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    lines = [line for line in probe(run_dir, "--bn-draws", "2").splitlines() if line.startswith("task 1")]
    labels = [line.split(": ")[1] for line in lines]
    assert labels == [
        "saved statistics",
        "draw 1 (one augmented pass)",
        "draw 2 (one augmented pass)",
        "clean (one un-augmented pass, cumulative)",
    ]
    epoch = results["best_epochs"][1]
    assert all(line.startswith(f"task 1, epoch {epoch} (recorded ") for line in lines)
    variances = [float(line.rsplit("mean ", 1)[1].rstrip(")")) for line in lines]
    assert variances[1] != variances[0] and variances[3] != variances[1]  # each pass moved the statistics
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before  # nothing written


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_instruction_sensitivity_matches_the_language_token_computed_directly(grid, tmp_path):
    from spread.benchmarks import get_benchmark
    from spread.models.text import task_embeddings
    from spread.training.checkpoint import load_policy
    from spread.training.config import load_run_config

    run_dir, results = copy_run(grid, "spread", tmp_path)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    rows = [line.split(" | ") for line in probe(run_dir, "--instruction-sensitivity").splitlines()]
    rows = {(row[0], row[1]): [float(x) for x in row[2:]] for row in rows if row[0].startswith("task ")}
    assert sorted(rows) == [("task 0", "task 1"), ("task 1", "task 0")]
    assert all(len(values) == 5 and all(v >= 0 for v in values) for values in rows.values())
    # the language token is one per task, so its relative change is that of the encoder's outputs
    cfg = load_run_config(run_dir)
    embeddings = task_embeddings(cfg, get_benchmark(results["benchmark"]), results["task_order"])
    policy = load_policy(run_dir / "policies" / "stage_1")
    with torch.no_grad():
        own, other = policy.language_encoder(embeddings[:2])
    expected = ((other - own).norm() / own.norm()).item()
    assert rows[("task 0", "task 1")][2] == pytest.approx(expected, abs=1e-3)
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before  # nothing written


def test_probe_policy_open_loop_reads_each_step_from_the_window_evaluation_would_give(grid, tmp_path):
    from spread.benchmarks import get_benchmark
    from spread.data.dataset import SequenceDataset
    from spread.data.demos import record_demos
    from spread.models.text import task_embeddings
    from spread.training.checkpoint import load_policy
    from spread.training.config import load_run_config

    run_dir, results = copy_run(grid, "er", tmp_path)
    config = json.loads((run_dir / "config.json").read_text())
    del config["content_sha256"]  # edited by hand: as a file without a digest, not refused as changed
    config["data"]["n_demos"] = 1  # the file's second demo is then one the run did not train on
    (run_dir / "config.json").write_text(json.dumps(config))
    rows = [line.split(" | ") for line in probe(run_dir, "--open-loop").splitlines()]
    rows = [row for row in rows if row[0].startswith("task ")]  # the header's first cell is "task"
    assert [row[:2] for row in rows] == [
        ["task 0", "trained (1)"], ["task 0", "held out (1)"],
        ["task 1", "trained (1)"], ["task 1", "held out (1)"],
    ]  # fmt: skip
    assert all(0 <= float(row[9]) <= 1 and 0 <= float(row[10]) <= 1 for row in rows)  # gripper
    assert all(row[i] == "n/a" or float(row[i]) >= 0 for row in rows for i in range(3, 9))  # 6 axes
    # the action at step t, computed directly: the demo's frames max(0, t-L+1)..t as one window
    script = load_script("probe_policy")
    cfg = load_run_config(run_dir)
    bench = get_benchmark(results["benchmark"])
    embedding = task_embeddings(cfg, bench, results["task_order"])[0]
    (path,) = record_demos(
        bench,
        Path(cfg.data.demo_dir),
        tasks=results["task_order"][:1],
        num_demos=1,
        image_size=cfg.data.image_size,
    )
    dataset = SequenceDataset.from_file(path, embedding, seq_len=cfg.data.seq_len)
    policy = load_policy(run_dir / "policies" / "stage_1")
    length, seq = dataset.demo_lengths[0], cfg.data.seq_len
    top, _, truth = script._demo_actions(policy, dataset, 0, length)
    assert top.shape == truth.shape == (length, 7)
    for t in (0, seq - 2, seq - 1, length - 1):
        frames = torch.arange(max(0, t - seq + 1), t + 1)
        window = {k: v[frames][None] for k, v in dataset.frames.items() if k != "actions"}
        window = {k: v.float() / 255 if v.dtype == torch.uint8 else v for k, v in window.items()}
        window["task_emb"] = embedding[None]
        with torch.no_grad():
            dist = policy(window).dist
        weights = dist.mixture_distribution.probs[0, -1]
        expected = dist.component_distribution.mean[0, -1, weights.argmax()]
        assert torch.allclose(top[t], expected, atol=1e-5), t
        assert torch.equal(truth[t], dataset.frames["actions"][t])


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_checkpoint_probes_the_newest_checkpoint_s_policy(grid, tmp_path):
    from spread.training.checkpoint import CheckpointStore, load_policy, save_policy

    def rows(*flags):
        return [
            line for line in probe(run_dir, "--open-loop", *flags).splitlines() if line.startswith("task ")
        ]

    run_dir, _ = copy_run(grid, "er", tmp_path)
    store = CheckpointStore(run_dir / "checkpoints")
    newest = store.folder(store.latest_number())
    saved = rows()  # the policy saved after stage 1
    for stage, same in ((1, True), (0, False)):  # the newest checkpoint made to hold that stage's policy
        save_policy(newest, load_policy(run_dir / "policies" / f"stage_{stage}"))
        assert (rows("--checkpoint") == saved) is same, stage
    shutil.rmtree(store.root)
    script = str(EXPERIMENTS / "probe_policy.py")
    result = subprocess.run(
        [sys.executable, script, str(run_dir), "1", "--open-loop", "--checkpoint"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "has no checkpoint" in result.stderr


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_probe_policy_instruction_sensitivity_asks_a_one_task_policy_about_the_tasks_to_come(grid):
    run_dir = grid / "tabletop_object" / "spread" / "seed0"
    script = str(EXPERIMENTS / "probe_policy.py")
    result = subprocess.run(
        [sys.executable, script, str(run_dir), "0", "--instruction-sensitivity"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert [line.split(" | ")[:2] for line in result.stdout.splitlines() if line.startswith("task ")] == [
        ["task 0", "task 1"]
    ]


def test_probe_policy_instruction_sensitivity_refuses_a_one_task_stream(grid, tmp_path):
    run_dir, _ = copy_run(grid, "spread", tmp_path, stages=[[0]])
    result = subprocess.run(
        [
            sys.executable,
            str(EXPERIMENTS / "probe_policy.py"),
            str(run_dir),
            "0",
            "--instruction-sensitivity",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "no other instruction to swap in" in result.stderr
    assert "Traceback" not in result.stderr


def test_probe_policy_refuses_a_negative_number_of_draws(grid):
    run_dir = grid / "tabletop_object" / "sequential" / "seed0"
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "probe_policy.py"), str(run_dir), "1", "--bn-draws", "-1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "--bn-draws must be >= 0" in result.stderr
    assert "Traceback" not in result.stderr


def test_probe_policy_refuses_bn_draws_for_a_policy_without_batchnorm(grid, monkeypatch, capsys):
    script = load_script("probe_policy")
    real_load = script.load_policy

    def load_without_batchnorm(policy_dir):  # no config builds one; strip the layers of a real policy
        policy = real_load(policy_dir)
        for module in list(policy.modules()):
            for name, child in list(module.named_children()):
                if isinstance(child, torch.nn.BatchNorm2d):
                    setattr(module, name, torch.nn.Identity())
        return policy

    monkeypatch.setattr(script, "load_policy", load_without_batchnorm)
    run_dir = grid / "tabletop_object" / "sequential" / "seed0"
    monkeypatch.setattr(sys, "argv", ["probe_policy.py", str(run_dir), "1", "--bn-draws", "2"])
    with pytest.raises(SystemExit) as exit_info:
        script.main()
    assert exit_info.value.code == 2
    assert "has no BatchNorm layer: nothing to re-draw" in capsys.readouterr().err


def test_probe_policy_refuses_packnet_whose_masks_the_saved_policy_lacks(grid, tmp_path):
    run_dir, _ = copy_run(grid, "er", tmp_path, algo="packnet")
    config = json.loads((run_dir / "config.json").read_text())
    del config["content_sha256"]  # edited by hand: as a file without a digest, not refused as changed
    config["algo"]["name"] = "packnet"  # the run's own config says which method it is
    (run_dir / "config.json").write_text(json.dumps(config))
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "probe_policy.py"), str(run_dir), "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "weight mask" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "where, stage, message",
    [
        ("missing", "1", "must be a run folder"),
        ("er", "5", "no policy saved after stage 5"),
        ("er", "-1", "no policy saved after stage -1"),
    ],
)
def test_probe_policy_names_a_missing_run_or_stage(grid, where, stage, message):
    run_dir = grid / "tabletop_object" / where / "seed0"
    result = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "probe_policy.py"), str(run_dir), stage],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and message in result.stderr
    assert "Traceback" not in result.stderr


def retrain(run_dir, out, *args):
    return subprocess.run(
        [sys.executable, str(EXPERIMENTS / "retrain_stage.py"), str(run_dir), "1", str(out), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.slow  # a diagnostic's whole pass over a trained run: 14-62 s
def test_retrain_stage_trains_from_the_saved_policy_and_scores_every_epoch(grid, tmp_path):
    run_dir = grid / "tabletop_object" / "sequential" / "seed0"
    out = tmp_path / "retrained"
    runs = [retrain(run_dir, out, "--seed", "7", "--every", "1", "train.warmup_steps=2") for _ in range(2)]
    assert all(result.returncode == 0 for result in runs), runs[0].stderr
    scores = json.loads((out / "scores.json").read_text())
    assert scores["seed"] == 7 and scores["overrides"] == ["train.warmup_steps=2"] and scores["epochs"] == [1]
    assert 0.0 <= scores["success"][0] <= 1.0
    assert runs[0].stdout == runs[1].stdout  # a rerun into the same folder replaces it, same stream
    assert f"stage 1 seed 7 epoch 1: success {scores['success'][0]:.2f}" in runs[0].stdout


@pytest.mark.parametrize(
    "where, args, message",
    [
        ("er", [], "is a er run; only Sequential runs"),
        ("sequential", ["train.warmup_step=3"], "train.warmup_step"),
        ("missing", [], "must be a run folder"),
    ],
)
def test_retrain_stage_refuses_what_it_cannot_retrain(grid, tmp_path, where, args, message):
    result = retrain(grid / "tabletop_object" / where / "seed0", tmp_path / "out", *args)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr


def test_retrain_stage_leaves_a_run_folder_given_as_out_alone(grid, tmp_path):
    other, _ = copy_run(grid, "er", tmp_path)
    before = sorted(p.relative_to(other) for p in other.rglob("*"))
    result = retrain(grid / "tabletop_object" / "sequential" / "seed0", other)
    assert result.returncode == 2 and "another configuration" in result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(p.relative_to(other) for p in other.rglob("*")) == before


def test_archive_runs_copies_complete_runs_with_paths_made_relative(grid, tmp_path):
    runs = tmp_path / "runs"
    run_dir = runs / "tabletop_object" / "er" / "seed0"
    shutil.copytree(grid / "tabletop_object" / "er" / "seed0", run_dir)
    results = json.loads((run_dir / "results.json").read_text())
    results["config"]["data"]["demo_dir"] = str(runs.resolve() / "demos" / "tabletop_object_32px_v3")
    (run_dir / "results.json").write_text(json.dumps(signed(results)))  # as a run writes it
    spec = RunSpec("tabletop_object", "er", 0, "smoke")
    (run_dir / "sweep_request.json").write_text(json.dumps(spec.request()))
    (run_dir / "eval" / "heldout").mkdir(parents=True)  # what `spread eval RUN --out RUN/eval/heldout` wrote
    evaluation = {"policy": str(run_dir.resolve() / "policies" / "stage_1"), "success_rate": 0.5}
    (run_dir / "eval" / "heldout" / "eval.json").write_text(json.dumps({**evaluation, "status": "complete"}))
    (run_dir / "eval" / "official").mkdir()  # interrupted: it resumes there, the archive waits for it
    (run_dir / "eval" / "official" / "eval.json").write_text(json.dumps({**evaluation, "status": "running"}))
    running = runs / "tabletop_object" / "spread" / "seed0"
    running.mkdir(parents=True)
    (running / "results.json").write_text(json.dumps(signed({**results, "status": "running"})))

    dest = tmp_path / "archive"
    archived, left_out = load_script("archive_runs").archive(runs, dest)
    assert archived == [run_dir.resolve()] and left_out == [running.resolve()]
    copied = dest / "tabletop_object" / "er" / "seed0"
    names = ["eval_heldout.json", "results.json", "sweep_request.json"]
    assert sorted(p.name for p in copied.iterdir()) == names
    kept_eval = json.loads((copied / "eval_heldout.json").read_text())
    policy = "tabletop_object/er/seed0/policies/stage_1"
    assert kept_eval == {"policy": policy, "success_rate": 0.5, "status": "complete"}
    kept = json.loads((copied / "results.json").read_text())
    assert kept["config"]["data"]["demo_dir"] == "demos/tabletop_object_32px_v3"
    assert digest_matches(kept)  # re-signed after its paths were made relative
    for entry in (kept, results):
        del entry["config"], entry["content_sha256"]
    assert kept == results
    assert str(tmp_path) not in (copied / "results.json").read_text()
    # the report reads the archive as it reads the runs
    assert [run.metrics for run in load_runs([dest]).runs] == [results["metrics"]]
    assert run_state(spec, dest) == "complete"  # put back under a sweep's folder, the run is skipped


def test_archive_runs_refuses_an_absolute_path_outside_the_grid_and_writes_nothing(grid, tmp_path):
    # the smoke grid's demo cache lies outside it: archiving would publish that folder's path
    dest = tmp_path / "archive"
    script = EXPERIMENTS / "archive_runs.py"
    command = [sys.executable, str(script), str(grid), str(dest)]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1
    assert "key 'config.data.demo_dir'" in result.stderr and "outside" in result.stderr
    assert "Traceback" not in result.stderr
    assert not dest.exists()


def test_archive_runs_names_a_corrupt_file(grid, tmp_path):
    runs = tmp_path / "runs"
    run_dir = runs / "tabletop_object" / "er" / "seed0"
    shutil.copytree(grid / "tabletop_object" / "er" / "seed0", run_dir)
    (run_dir / "results.json").write_text('{"status": "compl')
    command = [sys.executable, str(EXPERIMENTS / "archive_runs.py"), str(runs), str(tmp_path / "archive")]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1 and "results.json: not JSON" in result.stderr
    assert "Traceback" not in result.stderr


def test_archive_runs_names_a_corrupt_evaluation_and_writes_nothing(grid, tmp_path):
    runs = tmp_path / "runs"
    run_dir = runs / "tabletop_object" / "er" / "seed0"
    shutil.copytree(grid / "tabletop_object" / "er" / "seed0", run_dir)
    results = json.loads((run_dir / "results.json").read_text())
    results["config"]["data"]["demo_dir"] = str(runs.resolve() / "demos")  # archivable but for the eval
    (run_dir / "results.json").write_text(json.dumps(signed(results)))  # as a run writes it
    (run_dir / "eval" / "heldout").mkdir(parents=True)
    (run_dir / "eval" / "heldout" / "eval.json").write_text('{"success_rate": 0.')  # a cut-off write
    dest = tmp_path / "archive"
    command = [sys.executable, str(EXPERIMENTS / "archive_runs.py"), str(runs), str(dest)]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1 and "heldout/eval.json: not JSON" in result.stderr
    assert "Traceback" not in result.stderr and not dest.exists()


@pytest.mark.slow
def test_libero_cpu_script_trains_evaluates_archives_and_resumes(tmp_path):
    """experiments/libero_cpu.sh end to end on the embedded benchmark's smoke preset (its LIBERO
    run is hours): both runs, each final policy on held-out and official init states, an archive
    without this machine's paths; the same command again, here or on a fresh machine, does
    nothing new."""
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
        "BENCH": "tabletop_object",
        "PRESET": "smoke",
        "EPISODES": "3",
    }
    runs, archive = tmp_path / "runs", tmp_path / "archive"
    command = ["bash", str(EXPERIMENTS / "libero_cpu.sh"), str(runs), str(archive)]
    first = subprocess.run(command, capture_output=True, text=True, env=env)
    assert first.returncode == 0, first.stderr[-2000:]
    for algo in ("sequential", "spread"):
        kept = archive / "tabletop_object" / algo / "seed0"
        assert sorted(p.name for p in kept.iterdir()) == [
            "config.json", "eval_heldout.json", "eval_official.json", "policies", "results.json",
            "sweep_request.json",
        ]  # fmt: skip
        assert (kept / "policies" / "stage_1" / "model.safetensors").is_file()  # smoke: 2 stages
        heldout = json.loads((kept / "eval_heldout.json").read_text())
        official = json.loads((kept / "eval_official.json").read_text())
        assert (heldout["init_states"], official["init_states"]) == ("heldout", "official")
        assert str(tmp_path) not in (kept / "eval_heldout.json").read_text()
    spread_run = archive / "tabletop_object" / "spread" / "seed0"
    # Sequential trained the first stage, SPREAD loaded it
    assert json.loads((spread_run / "results.json").read_text())["first_stage_shared"] is True
    again = subprocess.run(command, capture_output=True, text=True, env=env)
    assert again.returncode == 0  # one sweep per method, each run archived as it finished
    assert (again.stdout + again.stderr).count("1 skipped (already complete)") == 2
    assert "init states): success" not in again.stdout  # every evaluation archived: none runs again
    shutil.rmtree(runs)  # a fresh machine: the archive alone says what is done
    fresh = subprocess.run(command, capture_output=True, text=True, env=env)
    assert fresh.returncode == 0 and "restored 2 runs" in fresh.stdout
    assert (fresh.stdout + fresh.stderr).count("1 skipped (already complete)") == 2


def test_archive_runs_running_names_a_corrupt_checkpoint_pointer(grid, tmp_path):
    runs = tmp_path / "runs"
    run_dir = runs / "tabletop_object" / "er" / "seed0"
    shutil.copytree(grid / "tabletop_object" / "er" / "seed0", run_dir)
    results = json.loads((run_dir / "results.json").read_text())
    results["config"]["data"]["demo_dir"] = str(runs.resolve() / "demos")
    (run_dir / "results.json").write_text(json.dumps(signed({**results, "status": "running"})))
    (run_dir / "checkpoints" / "latest.json").write_text('{"folder": "ckpt_0000')  # a cut-off write
    script = str(EXPERIMENTS / "archive_runs.py")
    command = [sys.executable, script, str(runs), str(tmp_path / "a"), "--running"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1 and "latest.json: corrupt checkpoint pointer" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "a").exists()


@pytest.mark.parametrize(
    "checksum, named",
    [
        ('{"sha256": "ab', "k.json: not JSON"),  # a cut-off write
        ('{"sha256": "ab", "source_run": "/elsewhere/run"}',
         "key 'source_run': '/elsewhere/run' is an absolute path"),  # another machine's folder
    ],
)  # fmt: skip
def test_archive_runs_first_stages_names_a_bad_checksum_file_and_writes_nothing(tmp_path, checksum, named):
    cache = tmp_path / "runs" / "first_stages"
    cache.mkdir(parents=True)
    (cache / "k.safetensors").write_bytes(b"tensors")
    (cache / "k.json").write_text(checksum)
    command = [
        sys.executable,
        str(EXPERIMENTS / "archive_runs.py"),
        str(tmp_path / "runs"),
        str(tmp_path / "a"),
    ]
    result = subprocess.run([*command, "--first-stages"], capture_output=True, text=True)
    assert result.returncode == 1 and named in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "a" / "first_stages").exists()


FAKE_SPREAD = """#!/usr/bin/env bash
echo "$*" >> "$SPREAD_CALLS"
"""


ABLATED = (
    "algo.lambda_image=0", "algo.lambda_text=0", "algo.lambda_extra=0", "algo.lambda_policy=0",
    "algo.rank=16", "algo.rank=32", "algo.rank=48", "algo.top_fraction=0.5", "algo.top_fraction=1.0",
)  # fmt: skip


def _recorded_sweeps(tmp_path, script: str, **env_vars) -> list[str]:
    """Run an experiments/ grid script with `spread` replaced by a recorder; its sweep calls."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "calls.txt"
    bin_dir.mkdir()
    (bin_dir / "spread").write_text(FAKE_SPREAD)
    (bin_dir / "spread").chmod(0o755)
    path = f"{bin_dir}:{Path(sys.executable).parent}:{os.environ['PATH']}"  # python: this one
    env = {**os.environ, "PATH": path, "SPREAD_CALLS": str(calls), "ARCHIVE_EVERY": "0", **env_vars}
    folders = [str(tmp_path / "runs"), str(tmp_path / "archive")]
    result = subprocess.run(
        ["bash", str(EXPERIMENTS / script), *folders], env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    assert calls.read_text().splitlines()[-1].startswith("report ")
    return sorted(line for line in calls.read_text().splitlines() if line.startswith("sweep"))


GRID_SPREAD = "algo.feature_reduction=mean algo.lambda_image=0.005"


@pytest.mark.parametrize(
    "phases, runs",
    [
        ("reference", [("spread", GRID_SPREAD), ("er", "default")]),
        ("scale", [("spread", "replay algo.lambda_image=0.0001"), ("spread", "replay algo.lambda_image=0 ")]),
        ("parts rank top", [("spread", f"algo.feature_reduction=mean {change}") for change in ABLATED]),
    ],
)  # fmt: skip
def test_long_ablations_runs_each_variant_once(tmp_path, phases, runs):
    """The script's plan (the runs themselves are docs/results/ablations22's), seed 0 throughout."""
    sweeps = _recorded_sweeps(tmp_path, "long_ablations.sh", PHASES=phases)
    assert len(sweeps) == len(runs)
    for algo, variant in runs:
        assert sum(f"--algos {algo} " in s and variant in s for s in sweeps) == 1, (algo, variant)
    assert all("--benchmarks tabletop_spatial" in s and "--seeds 0 " in s for s in sweeps)
    assert all("--preset long" in s and "--out " + str(tmp_path / "runs") in s for s in sweeps)


def test_long_grid_runs_a_chosen_seed_suite_and_pair(tmp_path):
    """The second seed of docs/findings.md: SPREAD and ER on tabletop_spatial, seed 1."""
    sweeps = _recorded_sweeps(tmp_path, "long_grid.sh", SEEDS="1", SUITES="tabletop_spatial", PAIRS="1")
    assert len(sweeps) == 2
    assert all("--benchmarks tabletop_spatial --seeds 1 --preset long" in s for s in sweeps)
    assert sum("--algos spread" in s and GRID_SPREAD in s for s in sweeps) == 1
    assert sum("--algos er --variant default" in s for s in sweeps) == 1


@pytest.mark.parametrize(
    "phases, expected",
    [  # (algo, variant, seed): every worker runs the three suites at one seed
        ("primary", [(a, "default", s) for s in (10, 11, 12) for a in ("spread", "er")]),
        ("uniform", [(a, "algo.memory_selection=uniform", s) for s in (10, 11) for a in ("spread", "er")]),
        ("m2distill", [("m2distill", "default", 10)]),
    ],
)
def test_paired37_runs_the_preregistered_blocks(tmp_path, phases, expected):
    """Issue 37's plan: new seeds 10-12, `long`, the three suites in one sweep per worker."""
    sweeps = _recorded_sweeps(tmp_path, "paired37.sh", PHASES=phases)
    got = sorted(
        (s.split("--algos ")[1].split()[0], s.split("--variant ")[1].split(" --override")[0],
         int(s.split("--seeds ")[1].split()[0]))
        for s in sweeps
    )  # fmt: skip
    assert got == sorted(expected)
    suites = "--benchmarks tabletop_spatial tabletop_object tabletop_goal --seeds"
    assert all(suites in s and "--preset long" in s for s in sweeps)


def test_libero_cpu_runs_issue_37_s_arm_one_method_at_a_time_over_its_seeds(tmp_path):
    """METHODS="er spread" SEEDS="10 11": ER (which trains each seed's first stage) before SPREAD."""
    sweeps = _recorded_sweeps(tmp_path, "libero_cpu.sh", METHODS="er spread", SEEDS="10 11")
    in_order = [
        line for line in (tmp_path / "calls.txt").read_text().splitlines() if line.startswith("sweep")
    ]
    assert [s.split(" --algos ")[1].split()[0] for s in in_order] == ["er", "spread"]
    assert all("--seeds 10 11 --preset libero-cpu" in s and "--benchmarks libero_object" in s for s in sweeps)


def test_skills40_runs_lotus_and_buds_at_a_paired_block_s_seed(tmp_path):
    """Issue 40's runs: one `long` LOTUS and one BUDS run on tabletop_object, at the seed of the
    paired experiment's tabletop_object block (10), so they sit beside its ER and SPREAD."""
    sweeps = _recorded_sweeps(tmp_path, "skills40.sh")
    assert sorted(s.split("--algos ")[1].split()[0] for s in sweeps) == ["buds", "lotus"]
    assert all("--benchmarks tabletop_object --seeds 10 --preset long" in s for s in sweeps)


@pytest.mark.parametrize("script, variable, value, message", [
    ("long_ablations.sh", "PHASES", "reference ranks", "unknown phase 'ranks'"),
    ("long_grid.sh", "PAIRS", "1 3", "unknown pair '3'"),
    ("paired37.sh", "PHASES", "primary libero", "unknown phase 'libero'"),
])  # fmt: skip
def test_grid_scripts_refuse_an_unknown_plan_entry_before_running_anything(
    tmp_path, script, variable, value, message
):
    env = {**os.environ, variable: value}
    command = ["bash", str(EXPERIMENTS / script), str(tmp_path / "runs"), str(tmp_path / "a")]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and message in result.stderr
    assert not (tmp_path / "runs").exists()  # refused before the first folder is made


def test_wait_pair_returns_when_the_workers_end_and_fails_on_a_signal(tmp_path):
    """The grid scripts' pair wait: the next pair starts when this one ends, not at the next archive
    time, and a worker stopped by a signal stops the grid."""
    script = f"""
        OUT={tmp_path} ARCHIVE={tmp_path} HERE={tmp_path}
        source {EXPERIMENTS / "sweep_workers.sh"}
        archive() {{ echo archived; }}
        (sleep 1) & a=$!; (exit 0) & b=$!
        ARCHIVE_EVERY=3600 wait_pair $a $b; echo "done $? after $SECONDS s"
        (sleep 1; kill -TERM $BASHPID) & a=$!; (exit 0) & b=$!
        wait_pair $a $b; echo "stopped $?"
    """
    result = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60)
    lines = result.stdout.split()
    done_after = int(result.stdout.split("done 0 after ")[1].split()[0])
    assert done_after <= 10 and "stopped 1" in result.stdout
    assert lines.count("archived") == 2  # once after each pair: never on the hour-long interval
