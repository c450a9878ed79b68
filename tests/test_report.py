"""`spread report`: validation of results.json, grouping, Table I / ablation tables, figures.

Fixtures are synthetic but schema-correct run folders (docs/architecture.md, schema_version 1);
their metrics are computed here with an independent float64 implementation of LIBERO's
formulas, so the tables can be checked number by number.
"""

from __future__ import annotations

import copy
import json
import math
import re
import zlib
from pathlib import Path

import numpy as np
import pytest
from matplotlib.container import BarContainer

from spread.integrity import signed
from spread.report import ResultsError, build_report, load_runs, read_results
from spread.report.aggregate import algo_keys_read, forgetting_per_step, group_runs, seen_success_per_step
from spread.report.tables import main_table, to_latex, to_markdown
from spread.results import MODALITIES, new_results, parse_results, write_results

K = 4
BASE_CONFIG = {
    "algo": {
        "rank": 48,
        "top_fraction": 0.9,
        "lambda_image": 0.005,
        "lambda_text": 0.005,
        "feature_reduction": "mean",
    },
    "train": {"epochs": 5, "batch_size": 32, "seed": 0},
    "out_dir": "somewhere",
}
# how much of a task each method keeps per later step, and how well it learns
RETENTION = {"sequential": 0.3, "er": 0.8, "spread": 0.9}
SKILL = {"sequential": 0.9, "er": 0.85, "spread": 0.88}


def reference_metrics(matrix: np.ndarray, curves: list[list[float]]) -> dict:
    """LIBERO's FWT/NBT/AUC in float64 (curve held at its peak; last task's NBT counts 0)."""
    n = matrix.shape[0]
    fwt, nbt, auc = [], [], []
    for k in range(n):
        curve = np.array(curves[k], dtype=np.float64)
        peak = int(np.argmax(curve))
        curve[peak:] = curve[peak]
        fwt_k = curve.mean()
        later = matrix[k + 1 :, k]
        nbt.append(float(np.mean(matrix[k, k] - later)) if len(later) else 0.0)
        auc.append(float((fwt_k + later.sum()) / (n - k)))
        fwt.append(float(fwt_k))
    return {"fwt": float(np.mean(fwt)), "nbt": float(np.mean(nbt)), "auc": float(np.mean(auc)),
            "per_task": {"fwt": fwt, "nbt": nbt, "auc": auc}}  # fmt: skip


def synthetic_results(
    algo: str, seed: int, benchmark: str = "tabletop_object", config=None, **fields
) -> dict:
    rng = np.random.default_rng(zlib.crc32(f"{algo}/{seed}/{benchmark}".encode()))
    skill = SKILL.get(algo, 0.8) - 0.05 * rng.random(K)
    retention = RETENTION.get(algo, 0.5)
    config = copy.deepcopy(BASE_CONFIG if config is None else config)
    if config["algo"].get("lambda_image") == 0:
        retention *= 0.85  # an ablated variant forgets more, so its rows differ from the default's
    matrix = np.zeros((K, K))
    for tau in range(K):
        for k in range(tau + 1):
            matrix[tau, k] = round(float(skill[k] * retention ** (tau - k)), 2)
    curves = [[0.0, round(0.6 * matrix[k, k], 2), matrix[k, k]] for k in range(K)]
    config["train"]["seed"] = seed
    results = new_results(
        benchmark=benchmark,
        algo=algo,
        seed=seed,
        preset="quick",
        protocol={"name": "sequential", "n_pretrain": 0},
        model_selection="official",
        config=config,
        tasks=[{"index": k, "name": f"task{k}", "language": f"do task {k}"} for k in range(K)],
        task_order=list(range(K)),
        stages=[[k] for k in range(K)],
        versions={},
    )
    results.update(
        status="complete",
        success_matrix=[[float(matrix[t, k]) if k <= t else None for k in range(K)] for t in range(K)],
        curves=curves,
        curve_epochs=[[0, 2, 5]] * K,
        metrics=reference_metrics(matrix, curves),
        drift={m: list(0.1 * (1 - retention) * (1 + rng.random(K - 1))) for m in MODALITIES},
    )
    results.update(fields)
    return results


def write_run(root: Path, results: dict, tag: str = "default") -> Path:
    folder = root / results["benchmark"] / results["algo"] / tag / f"seed{results['seed']}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(results))
    return folder


def default_config(run):
    config = copy.deepcopy(BASE_CONFIG)
    config["train"]["seed"] = run.seed
    return config


@pytest.fixture
def runs_root(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    for benchmark in ("tabletop_object", "tabletop_goal"):
        for algo in ("sequential", "er", "spread"):
            for seed in range(3):
                write_run(root, synthetic_results(algo, seed, benchmark))
    return root


def test_table_numbers_are_mean_and_stderr_over_seeds(runs_root: Path) -> None:
    loaded = load_runs([runs_root])
    groups = group_runs(loaded.runs, default_config=default_config)
    assert len(groups) == 1
    table = main_table(groups[0])
    assert table.row_labels == ["Sequential", "ER", "SPREAD"]  # the paper's names and order
    assert table.column_groups == ["tabletop_object", "tabletop_goal"]  # the paper's order
    for row, algo in zip(table.cells, ["sequential", "er", "spread"]):
        for j, (benchmark, metric) in enumerate(table.columns):
            values = [synthetic_results(algo, s, benchmark)["metrics"][metric] for s in range(3)]
            expected_se = np.std(values, ddof=1) / math.sqrt(3)
            assert row[j].mean == pytest.approx(np.mean(values), abs=1e-12)
            assert row[j].stderr == pytest.approx(expected_se, abs=1e-12)
            assert row[j].n == 3


def test_best_bold_second_underlined_in_each_metric_direction(runs_root: Path) -> None:
    groups = group_runs(load_runs([runs_root]).runs, default_config=default_config)
    table = main_table(groups[0])
    md = to_markdown(table)
    for j, (_, metric) in enumerate(table.columns):
        means = [row[j].mean for row in table.cells]
        order = np.argsort(means)
        best, second = (order[0], order[1]) if metric == "nbt" else (order[-1], order[-2])
        assert table.cells[best][j].rank == 0
        assert table.cells[second][j].rank == 1
        assert f"**{100 * means[best]:.1f}**" in md
        assert f"<u>{100 * means[second]:.1f}</u>" in md
    # sequential forgets most, so it never has the best NBT
    nbt_columns = [j for j, (_, m) in enumerate(table.columns) if m == "nbt"]
    assert all(table.cells[0][j].rank is None for j in nbt_columns)
    tex = to_latex(table)
    assert r"\textbf{" in tex and r"\underline{" in tex and r"($\pm$" in tex
    assert "tabletop\\_object" in tex


def test_the_terminal_table_is_plain_aligned_text_with_best_and_second_marked(runs_root: Path) -> None:
    """What `spread quickstart`, `report` and `sweep` print: no Markdown or HTML, a suite's heading
    over its columns, every row as wide as the header, '*' best and '+' second as the Markdown
    table's bold and underline."""
    from spread.report.tables import to_text

    table = main_table(group_runs(load_runs([runs_root]).runs, default_config=default_config)[0])
    text = to_text(table)
    assert "**" not in text and "<u>" not in text and "|" not in text
    title, heading, header, rule, *rows = text.splitlines()
    assert heading.split() == ["tabletop_object", "tabletop_goal"] and header.split()[:3] == [
        "Method",
        "FWT",
        "↑",
    ]
    body = rows[: len(table.row_labels)]
    assert {len(line) for line in [header, rule, *body]} == {len(rule)}
    for j, (_, metric) in enumerate(table.columns):
        means = [row[j].mean for row in table.cells]
        order = np.argsort(means)
        best, second = (order[0], order[1]) if metric == "nbt" else (order[-1], order[-2])
        assert f"{100 * means[best]:.1f}*" in body[best] and f"{100 * means[second]:.1f}+" in body[second]


def test_cells_of_one_seed_show_no_error_and_latex_parentheses_balance(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    for seed in range(2):
        write_run(root, synthetic_results("er", seed))
    write_run(root, synthetic_results("sequential", 0))
    table = main_table(group_runs(load_runs([root]).runs, default_config=default_config)[0])
    md, tex = to_markdown(table), to_latex(table)
    rows = {line.split(" | ")[0][2:]: line for line in md.splitlines() if line.startswith("| ")}
    er_row, sequential_row = rows["ER"], rows["Sequential"]
    assert "±" in er_row and "(n=" not in er_row  # two seeds: the common count
    assert "±" not in sequential_row and sequential_row.count("(n=1)") == 3  # one seed: its value alone
    sequential_tex = next(line for line in tex.splitlines() if line.startswith("Sequential &"))
    assert r"\pm" not in sequential_tex and "(n=1)" in sequential_tex
    er_tex = next(line for line in tex.splitlines() if line.startswith("ER &"))
    assert er_tex.count(r"($\pm$") == 3
    for line in (sequential_tex, er_tex):
        assert line.count("(") == line.count(")"), line


def test_protocols_and_model_selection_never_averaged_together(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    for seed in range(2):
        write_run(root, synthetic_results("er", seed))
        heldout = synthetic_results("er", seed, model_selection="heldout")
        write_run(root / "heldout", heldout)
        pretrain = synthetic_results(
            "er", seed, protocol={"name": "pretrain-then-sequential", "n_pretrain": 2}
        )
        write_run(root / "pretrain", pretrain)
    report = build_report([root], tmp_path / "report", figures=False, default_config=default_config)
    keys = {(g.group.key.protocol.label, g.group.key.model_selection) for g in report.groups}
    assert keys == {
        ("sequential", "official"),
        ("sequential", "heldout"),
        ("pretrain-then-sequential (n_pretrain=2)", "official"),
    }
    for output in report.groups:
        assert all(len(v.runs) == 2 for v in output.group.variants)
        assert output.group.key.protocol.label in output.main.caption
    index = report.index.read_text()
    assert "model selection heldout" in index and "pretrain-then-sequential" in index


def test_ablations_are_their_own_rows_labelled_by_differing_keys(runs_root: Path, tmp_path: Path) -> None:
    for seed in range(3):
        rank16 = copy.deepcopy(BASE_CONFIG)
        rank16["algo"]["rank"] = 16
        write_run(runs_root, synthetic_results("spread", seed, config=rank16), tag="algo.rank=16")
        no_image = copy.deepcopy(BASE_CONFIG)
        no_image["algo"]["lambda_image"] = 0.0
        write_run(runs_root, synthetic_results("spread", seed, config=no_image), tag="algo.lambda_image=0")
        summed = copy.deepcopy(BASE_CONFIG)
        summed["algo"].update(feature_reduction="sum", lambda_image=0.0001)
        write_run(runs_root, synthetic_results("spread", seed, config=summed), tag="summed")
    report = build_report([runs_root], tmp_path / "report", figures=False, default_config=default_config)
    (output,) = report.groups
    assert output.main.row_labels == ["Sequential", "ER", "SPREAD"]  # ablations stay out of Table I
    titles = [t.title for t in output.ablations]
    assert any("(rank)" in t for t in titles) and any("(loss components)" in t for t in titles)
    rank_table = next(t for t in output.ablations if "(rank)" in t.title)
    assert rank_table.row_labels == ["SPREAD (default: rank=48)", "SPREAD (rank=16)"]
    loss_table = next(t for t in output.ablations if "loss components" in t.title)
    assert loss_table.row_labels == ["SPREAD (default: lambda_image=0.005)", "SPREAD (no lambda_image)"]
    scale_table = next(t for t in output.ablations if "(distillation scale)" in t.title)
    assert scale_table.row_labels == [
        "SPREAD (default: feature_reduction=mean, lambda_image=0.005)",
        "SPREAD (feature_reduction=sum, lambda_image=0.0001)",
    ]


def test_table_two_shows_the_last_policy_the_fresh_tasks_and_the_drift(tmp_path: Path) -> None:
    """Final success, fresh tasks (own-stage success >= 0.5) and mean drift, over seeds, per suite."""
    root = tmp_path / "runs"
    runs = [synthetic_results("er", seed) for seed in range(2)]
    runs[0]["success_matrix"][0][0] = 0.45  # seed 0 learnt task 0 to less than half when it was fresh
    for results in runs:
        write_run(root, results)
    report = build_report([root], tmp_path / "report", figures=False, default_config=default_config)
    (output,) = report.groups
    table = output.details
    assert table.row_labels == ["ER"]
    finals = [np.mean(r["success_matrix"][-1]) for r in runs]
    fresh = [sum(r["success_matrix"][k][k] >= 0.5 for k in range(K)) for r in runs]
    drift = [np.mean(r["drift"]["agentview"]) for r in runs]
    final_cell, fresh_cell, drift_cell, _ = table.cells[0]
    assert final_cell.mean == pytest.approx(np.mean(finals)) and final_cell.n == 2
    assert final_cell.stderr == pytest.approx(np.std(finals, ddof=1) / math.sqrt(2))
    assert (fresh_cell.mean, fresh[0], fresh[1]) == pytest.approx(((K - 1 + K) / 2, K - 1, K))
    assert drift_cell.mean == pytest.approx(np.mean(drift))
    markdown = (tmp_path / "report" / "table2.md").read_text()
    assert "fresh ≥ 0.5 ↑" in markdown and "agentview drift ↓" in markdown
    assert f"{np.mean(fresh):.1f} ± 0.5" in markdown and f"{100 * np.mean(finals):.1f} ±" in markdown
    assert "Table II" in report.index.read_text()
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    (entry,) = summary["groups"][0]["variants"]
    assert entry["fresh"] == {"mean": np.mean(fresh), "stderr": 0.5, "n": 2}


def test_a_setting_the_method_never_reads_does_not_make_a_variant(tmp_path: Path) -> None:
    """A preset that changes SPREAD's loss weights leaves Sequential's runs one variant."""
    root = tmp_path / "runs"
    for algo in ("sequential", "spread"):
        for seed, lambda_image in ((0, 0.03), (1, 0.005)):
            config = copy.deepcopy(BASE_CONFIG)
            config["algo"].update(name=algo, lambda_image=lambda_image)
            write_run(root, synthetic_results(algo, seed, config=config))
    (group,) = group_runs(load_runs([root]).runs, default_config=lambda run: None)
    by_algo = {}
    for variant in group.variants:
        by_algo.setdefault(variant.algo, []).append(variant)
    assert [len(v.runs) for v in by_algo["sequential"]] == [2]
    assert sorted(len(v.runs) for v in by_algo["spread"]) == [1, 1]  # SPREAD reads it: two variants
    assert algo_keys_read("sequential") == {"name"}
    assert {"lambda_image", "rank", "n_memories"} <= algo_keys_read("spread")
    assert algo_keys_read("no-such-method") is None  # then every setting is compared


def test_without_known_default_every_variant_is_labelled(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    other = copy.deepcopy(BASE_CONFIG)
    other["train"]["epochs"] = 9
    write_run(root, synthetic_results("er", 0), tag="a")
    write_run(root, synthetic_results("er", 0, config=other), tag="b")
    (group,) = group_runs(load_runs([root]).runs, default_config=lambda run: None)
    assert sorted(v.label for v in group.main_variants()) == ["ER (epochs=5)", "ER (epochs=9)"]


@pytest.mark.parametrize("layout", ["<algo>/seed<k>", "<algo>/default/seed<k>"])
def test_without_known_default_the_sweeps_default_folder_tells_it(tmp_path: Path, layout: str) -> None:
    root = tmp_path / "runs"
    other = copy.deepcopy(BASE_CONFIG)
    other["train"]["epochs"] = 9
    default = synthetic_results("er", 0)
    if layout == "<algo>/seed<k>":
        folder = root / "tabletop_object" / "er" / "seed0"
        folder.mkdir(parents=True)
        (folder / "results.json").write_text(json.dumps(default))
    else:
        write_run(root, default)
    write_run(root, synthetic_results("er", 0, config=other), tag="epochs=9")
    (group,) = group_runs(load_runs([root]).runs, default_config=lambda run: None)
    assert [v.label for v in group.main_variants()] == ["ER"]


def test_a_setting_is_one_row_on_every_suite_when_no_default_is_known(tmp_path: Path) -> None:
    """Run alone on one suite (nothing to tell it from there) and beside another setting on a
    second suite, one setting of a method is one row of Table I, labelled alike on both."""
    root = tmp_path / "runs"
    other = copy.deepcopy(BASE_CONFIG)
    other["train"]["epochs"] = 9
    settings = {"tabletop_object": [BASE_CONFIG], "tabletop_spatial": [BASE_CONFIG, other]}
    for benchmark, configs in settings.items():
        for tag, config in zip("ab", configs):
            write_run(root, synthetic_results("er", 0, benchmark, config=config), tag=tag)
    (group,) = group_runs(load_runs([root]).runs, default_config=lambda run: None)
    labels = sorted((v.benchmark, v.label) for v in group.main_variants())
    assert labels == [
        ("tabletop_object", "ER (epochs=5)"),
        ("tabletop_spatial", "ER (epochs=5)"),
        ("tabletop_spatial", "ER (epochs=9)"),
    ]


def test_per_step_quantities_match_float64_reference() -> None:
    results = synthetic_results("sequential", 0)
    run = parse_results(results, "x/results.json")
    mat = np.array([[np.nan if v is None else v for v in row] for row in results["success_matrix"]])
    np.testing.assert_allclose(seen_success_per_step(run), [np.nanmean(mat[t, : t + 1]) for t in range(K)])
    forgetting = forgetting_per_step(run)
    assert np.isnan(forgetting[0])
    for tau in range(1, K):
        assert forgetting[tau] == pytest.approx(sum(mat[k, k] - mat[tau, k] for k in range(tau)) / tau)


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda r: r.pop("success_matrix"), "success_matrix"),
        (lambda r: r.update(schema_version=2), "schema_version"),
        (lambda r: r.update(status="done"), "status"),
        (lambda r: r["success_matrix"][1].__setitem__(0, 1.5), "success_matrix[1][0]"),
        (lambda r: r["success_matrix"][2].__setitem__(2, None), "success_matrix[2][2]"),
        (lambda r: r["success_matrix"].pop(), "success_matrix"),
        (lambda r: r["metrics"].__setitem__("auc", float("nan")), "metrics.auc"),
        (lambda r: r["metrics"]["per_task"]["fwt"].pop(), "metrics.per_task.fwt"),
        (lambda r: r.update(seed="0"), "seed"),
        (lambda r: r["drift"].__setitem__("language", ["x"]), "drift.language[0]"),
        (lambda r: r["curves"][0].__setitem__(0, -0.1), "curves[0][0]"),
        # keys the figures read (each a traceback in the 3,000-case fuzz before they were checked)
        (lambda r: r["tasks"][1].__setitem__("index", {"a": 1}), "tasks[1].index"),
        (lambda r: r["tasks"].__setitem__(0, "pick"), "tasks[0]"),
        (lambda r: r["tasks"][0].__setitem__("language", 7), "tasks[0].language"),
        (lambda r: r.update(curve_epochs=[[0, [1, 2]]]), "curve_epochs[0]"),
        (lambda r: r.update(curve_epochs={"0": [0]}), "curve_epochs"),
        (lambda r: r.update(first_stage={"key": ["x"]}), "first_stage"),
        (lambda r: r.update(audit={"0": "entries"}), "audit.0"),
    ],
)
def test_schema_errors_name_file_and_key(tmp_path: Path, mutate, key: str) -> None:
    results = synthetic_results("er", 0)
    mutate(results)
    folder = write_run(tmp_path, results)
    with pytest.raises(ResultsError) as info:
        read_results(folder / "results.json")
    assert info.value.key == key
    assert str(folder / "results.json") in str(info.value) and key in str(info.value)


def test_corrupt_file_is_skipped_with_warning_or_fatal_when_strict(runs_root: Path, tmp_path: Path) -> None:
    bad = runs_root / "tabletop_object" / "er" / "default" / "seed9"
    bad.mkdir(parents=True)
    (bad / "results.json").write_text('{"schema_version": 1, "status": ')
    with pytest.warns(UserWarning, match="not valid JSON"):
        report = build_report([runs_root], tmp_path / "r", figures=False, default_config=default_config)
    assert len(report.skipped) == 1 and "seed9" in str(report.skipped[0])
    assert "Skipped results files" in report.index.read_text()
    with pytest.raises(ResultsError, match="not valid JSON"):
        load_runs([runs_root], strict=True)


def test_no_results_and_missing_path_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no results.json"):
        load_runs([tmp_path])
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_runs([tmp_path / "nope"])


@pytest.mark.parametrize("layout", ["rows to come null", "rows to come absent"])
def test_running_runs_are_marked_and_not_averaged(runs_root: Path, tmp_path: Path, layout: str) -> None:
    partial = synthetic_results("er", 3, status="running")
    if layout == "rows to come null":  # as the trainer writes a run in progress
        partial["success_matrix"][2:] = [[None] * 4 for _ in range(2)]
    else:
        partial["success_matrix"] = partial["success_matrix"][:2]
    partial.pop("metrics")
    write_run(runs_root, partial)
    report = build_report([runs_root], tmp_path / "r", figures=False, default_config=default_config)
    er = next(
        v for v in report.groups[0].group.variants if v.algo == "er" and v.benchmark == "tabletop_object"
    )
    assert er.seeds == [0, 1, 2] and len(er.incomplete) == 1
    assert "still running" in report.index.read_text() and "2 of 4 tasks learned" in report.index.read_text()


def test_a_running_run_with_a_gap_in_its_rows_is_refused(tmp_path: Path) -> None:
    partial = synthetic_results("er", 0, status="running")
    partial["success_matrix"][1] = [None] * 4  # row 2 evaluated, row 1 not: not a run in progress
    partial["success_matrix"][3] = [None] * 4
    with pytest.raises(ResultsError, match=r"success_matrix\[1\]\[0\].*already learned"):
        parse_results(partial, tmp_path / "results.json")


def test_duplicate_seed_counts_once(runs_root: Path) -> None:
    write_run(runs_root / "copy", synthetic_results("er", 0))
    with pytest.warns(UserWarning, match="seed 0"):
        groups = group_runs(load_runs([runs_root]).runs, default_config=default_config)
    er = next(v for v in groups[0].variants if v.algo == "er" and v.benchmark == "tabletop_object")
    assert er.seeds == [0, 1, 2]


def test_full_report_writes_tables_figures_and_cli(runs_root: Path, tmp_path: Path, capsys) -> None:
    from spread.cli import main

    out = tmp_path / "report"
    assert main(["report", str(runs_root), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Table I" in printed and "± " in printed
    for name in ("report.md", "summary.json", "table1.md", "table1.tex"):
        assert (out / name).is_file()
    figures = {p.name for p in (out / "figures").iterdir()}
    for stem in ("success_per_step", "fwt_per_step", "nbt_per_step", "success_matrix", "drift_radar"):
        assert f"{stem}_tabletop_object.png" in figures and f"{stem}_tabletop_object.pdf" in figures
    summary = json.loads((out / "summary.json").read_text())
    assert {v["algo"] for v in summary["groups"][0]["variants"]} == {"sequential", "er", "spread"}
    assert main(["report", str(tmp_path / "missing"), "--out", str(out)]) == 2


def test_drift_of_a_stream_too_short_for_a_radar_is_drawn_as_bars(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    for algo in ("sequential", "spread"):
        results = synthetic_results(algo, 0)
        results["drift"] = {m: values[:2] for m, values in results["drift"].items()}  # two steps (3 tasks)
        write_run(root, results)
    report = build_report([root], tmp_path / "r", default_config=default_config)
    figures = {p.name for p in (tmp_path / "r" / "figures").iterdir()}
    assert "drift_bars_tabletop_object.png" in figures and "drift_bars_tabletop_object.pdf" in figures
    assert not any(name.startswith("drift_radar") for name in figures)
    assert any(path.name == "drift_bars_tabletop_object.png" for g in report.groups for path in g.files)


def test_drift_bars_show_the_mean_and_standard_error_over_seeds(tmp_path: Path, monkeypatch) -> None:
    from spread.report import figures

    root = tmp_path / "runs"
    per_seed = []
    for seed in range(3):
        results = synthetic_results("spread", seed)
        results["drift"] = {m: values[:2] for m, values in results["drift"].items()}
        per_seed.append(np.array(results["drift"]["language"], dtype=np.float64))
        write_run(root, results)
    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, out_dir, name: drawn.append((name, fig)) or [])
    (group,) = group_runs(load_runs([root]).runs, default_config=default_config)
    figures.drift_figure(group, "tabletop_object", group.variants, tmp_path / "figures")
    ((name, fig),) = drawn
    assert name == "drift_bars_tabletop_object"
    panel = next(ax for ax in fig.axes if ax.get_title() == "Language")
    (bars,) = [c for c in panel.containers if isinstance(c, BarContainer)]
    stacked = np.vstack(per_seed)  # the float64 reference: mean, std(ddof=1) / sqrt(n)
    assert [patch.get_height() for patch in bars.patches] == pytest.approx(stacked.mean(axis=0))
    (error_lines,) = bars.errorbar.lines[2]
    tops = np.array([segment[1, 1] for segment in error_lines.get_segments()])
    expected = stacked.std(axis=0, ddof=1) / math.sqrt(len(per_seed))
    assert tops - stacked.mean(axis=0) == pytest.approx(expected)
    figures.plt.close(fig)  # _save, which closes it, was replaced


def test_videos_need_saved_policies_and_say_so(runs_root: Path, tmp_path: Path) -> None:
    report = build_report(
        [runs_root], tmp_path / "r", figures=False, videos=True, default_config=default_config
    )
    video_notes = [note for note in report.notes if "video" in note]
    assert video_notes and all("videos not available" in note for note in video_notes)
    assert "no saved final policy" in report.index.read_text()


def test_no_valid_run_lists_every_file_and_why(tmp_path: Path) -> None:
    for seed, text in ((0, '{"schema_version": 1, "status": '), (1, "[]")):
        folder = tmp_path / "tabletop_object" / "er" / "default" / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "results.json").write_text(text)
    with pytest.raises(ResultsError) as info:
        load_runs([tmp_path])
    message = str(info.value)
    assert message.startswith("none of the 2 results files is valid: ")
    assert f"{tmp_path / 'tabletop_object/er/default/seed0/results.json'}: not valid JSON" in message
    assert "seed1/results.json: the top level must be a JSON object, not a list" in message
    assert info.value.path is None


def test_an_audited_run_gets_its_gradient_audit_figure(tmp_path: Path, monkeypatch) -> None:
    """One figure per audited run, with a line per term on each panel that can show it."""
    import spread.report.figures as figures

    entry = {"epoch": 1, "phase": 0, "steps": 4, "audited_steps": 2, "clip_fraction": 1.0, "grad_norm": 300.0,
             "terms": {"bc": {"value": -3.0, "all_norm": 300.0, "trunk_norm": 0.3, "transformer_norm": 2.0,
                              "all_cos_bc": 1.0, "trunk_cos_bc": 1.0},
                       "distill/image": {"value": 0.5, "all_norm": 20.0, "trunk_norm": 20.0,
                                         "transformer_norm": 0.0, "all_cos_bc": 0.01, "trunk_cos_bc": 0.1},
                       "distill/text": {"value": 0.01, "all_norm": 0.4, "trunk_norm": 0.0,
                                        "transformer_norm": 0.0, "all_cos_bc": 0.0,
                                        "trunk_cos_bc": None}}}  # fmt: skip
    root = tmp_path / "runs"
    write_run(root, synthetic_results("spread", 0, audit={"0": [entry], "1": [entry, entry]}))
    write_run(root, synthetic_results("er", 0))
    drawn = []
    real_plot = figures.plt.Axes.plot
    monkeypatch.setattr(
        figures.plt.Axes, "plot", lambda ax, *a, **k: drawn.append(k.get("label")) or real_plot(ax, *a, **k)
    )
    written = figures.audit_figure(read_results(root / "tabletop_object/spread/default/seed0/results.json"),
                                   tmp_path / "figures")  # fmt: skip
    assert {p.name for p in written} == {
        "audit_tabletop_object_spread_seed0.png",
        "audit_tabletop_object_spread_seed0.pdf",
    }
    # all parameters: bc, image, text; trunks: bc and image (text has none there); cosine: image
    assert drawn == ["bc", "distill/image", "distill/text", "bc", "distill/image", "distill/image"]
    assert (
        figures.audit_figure(read_results(root / "tabletop_object/er/default/seed0/results.json"), tmp_path)
        == []
    )
    report = build_report([root], tmp_path / "report")
    assert any(p.name == "audit_tabletop_object_spread_seed0.png" for g in report.groups for p in g.files)


def test_write_results_refuses_what_it_could_not_read_back_and_keeps_the_file(tmp_path: Path) -> None:
    path = tmp_path / "results.json"
    good = synthetic_results("er", 0)
    write_results(path, good)
    assert read_results(path).algo == "er"
    bad = copy.deepcopy(good)
    bad["success_matrix"][1][0] = 1.5
    with pytest.raises(ResultsError, match=r"success_matrix\[1\]\[0\]"):
        write_results(path, bad)
    assert json.loads(path.read_text()) == signed(good)  # the file on disk is the last good one


def _with_first_stage(results: dict, c00: float, curve0: list[float]) -> dict:
    """``results`` with task 0's stage-0 score and curve replaced (metrics recomputed to match)."""
    results = copy.deepcopy(results)
    results["success_matrix"][0][0] = c00
    results["curves"][0] = list(curve0)
    matrix = np.array([[np.nan if v is None else v for v in row] for row in results["success_matrix"]])
    results["metrics"] = reference_metrics(matrix, results["curves"])
    return results


def test_report_says_when_runs_that_share_a_first_stage_start_from_different_ones(tmp_path: Path) -> None:
    er = synthetic_results("er", 0)
    stage0 = (er["success_matrix"][0][0], er["curves"][0])
    alike = [er, _with_first_stage(synthetic_results("spread", 0), *stage0)]
    alike.append(synthetic_results("er", 1))  # another seed: another first stage, rightly
    alike.append(synthetic_results("multitask", 0))  # learns every task at once: no plain first stage
    for results in alike:
        write_run(tmp_path / "alike", results)
    assert build_report([tmp_path / "alike"], tmp_path / "report_alike", figures=False).notes == []

    other = _with_first_stage(
        synthetic_results("spread", 0, versions={"cpu": "AVX512"}), 0.55, [0.0, 0.3, 0.55]
    )
    # ER ran on an AVX-512 machine but loaded the snapshot Sequential trained on an AVX2 one
    er = {**er, "versions": {"cpu": "AVX512"}, "first_stage": {"key": "k", "trained_on_cpu": "AVX2"}}
    sequential = _with_first_stage(synthetic_results("sequential", 0, versions={"cpu": "AVX2"}), *stage0)
    for results, demos in ((er, "demos"), (other, "/another/checkout/runs/demos"), (sequential, "demos")):
        results["config"] = {**results["config"], "data": {"demo_dir": demos}}  # where, not what it learns
        write_run(tmp_path / "differ", results)
    notes = build_report([tmp_path / "differ"], tmp_path / "report_differ", figures=False).notes
    assert len(notes) == 1
    assert "tabletop_object, seed 0" in notes[0] and "2 different ones" in notes[0]
    assert f"er, sequential (c_00 {stage0[0]:g}" in notes[0] and "spread (c_00 0.55" in notes[0]
    assert "CPU AVX2)" in notes[0] and "CPU AVX512)" in notes[0]
    assert "## Notes" in (tmp_path / "report_differ" / "report.md").read_text()


def _evaluation(stage: int, init_states: str, successes: dict, status="complete") -> str:
    """An eval.json as `spread eval` writes it, with only the fields the report reads besides."""
    tasks = [{"index": k, "language": f"do task {k}", "successes": s} for k, s in successes.items()]
    rate = float(np.mean([np.mean(s) for s in successes.values()]))
    record = {"schema_version": 1, "status": status, "benchmark": "tabletop_object", "stage": stage}
    record.update(init_states=init_states, tasks=tasks)
    return json.dumps({**record, "success_rate": rate})


@pytest.mark.parametrize(
    ("mutate", "problem"),
    [
        (lambda r: r.update(stage="3"), "stage: expected a stage index"),
        (lambda r: r.update(schema_version=2), "schema_version"),
        (lambda r: r["tasks"][0].update(successes=[1, 0]), "tasks[0].successes: expected a list of booleans"),
        (lambda r: r["tasks"][0].pop("index"), "tasks[0]: expected an object with a task index"),
        (lambda r: r["tasks"][1].update(language={"en": "x"}), "tasks[1].language"),
        (lambda r: r.update(success_rate=None), "a complete evaluation must have one"),
        (lambda r: r.update(tasks={"0": []}), "tasks: expected a list"),
    ],
)
def test_an_off_schema_eval_json_is_named_with_its_key_and_left_out(tmp_path: Path, mutate, problem) -> None:
    """eval.json's one schema (spread.evaluation.records): the report's note names the file and the
    key; the writer refuses to write such a record at all."""
    from spread.evaluation.records import EvalFileError, write_eval

    run = write_run(tmp_path / "runs", synthetic_results("spread", 0))
    record = json.loads(_evaluation(K - 1, "heldout", {0: [True, False], 1: [False, False]}))
    mutate(record)
    (run / "eval_heldout.json").write_text(json.dumps(record))
    report = build_report([tmp_path / "runs"], tmp_path / "report", figures=False)
    note = next(n for n in report.notes if "eval_heldout.json" in n)
    assert "is not a readable eval.json" in note and problem in note and "left out" in note
    with pytest.raises(EvalFileError, match=re.escape(problem)):
        write_eval(tmp_path / "eval.json", record)
    assert not (tmp_path / "eval.json").exists()


def test_saved_policy_evaluations_sit_beside_the_success_matrix(tmp_path: Path) -> None:
    results = synthetic_results("spread", 0)
    run = write_run(tmp_path / "runs", results)
    last = K - 1
    heldout = {0: [True, False, False, False], 1: [True, True, False, False]}
    (run / "eval_heldout.json").write_text(_evaluation(last, "heldout", heldout))
    (run / "eval" / "official").mkdir(parents=True)  # a run folder's layout, before archiving
    official = {0: [True, True, False, False], 1: [True, True, True, True]}
    (run / "eval" / "official" / "eval.json").write_text(_evaluation(last, "official", official))
    (run / "eval_partial.json").write_text(_evaluation(last, "ids0-1", {0: [True]}, "running"))
    (run / "eval_cut.json").write_text('{"status": "complete", "tasks": [')

    report = build_report([tmp_path / "runs"], tmp_path / "report", figures=False)
    text = (tmp_path / "report" / "report.md").read_text()
    matrix = results["success_matrix"][last]
    assert "## Saved-policy evaluations (`spread eval`)" in text
    where = "tabletop_object/spread/default/seed0"
    assert f"#### spread on tabletop_object, seed 0 ({where}), stage {last} policy" in text
    assert "| task | success matrix (stage 3) | heldout | official |" in text
    assert f"| 0: do task 0 | {matrix[0]:.2f} | 0.25 (1/4) | 0.50 (2/4) |" in text
    assert f"| 1: do task 1 | {matrix[1]:.2f} | 0.50 (2/4) | 1.00 (4/4) |" in text
    assert "| mean |  | 0.38 | 0.75 |" in text
    assert sorted(e["name"] for e in report.evaluation_summary) == ["heldout", "official"]
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["evaluations"][0]["tasks"][1] == {"index": 1, "successes": 2, "episodes": 4}
    partial = "eval_partial.json: still running (stage 3, 1 task(s) so far); left out"
    assert any(partial in note for note in report.notes)
    assert any("eval_cut.json is not a readable eval.json" in note for note in report.notes)


def _paired_root(tmp_path: Path) -> tuple[Path, dict, dict]:
    """ER and SPREAD from one first stage (its cache key) per block; returns the root, and the AUC
    and mean language drift of each (algo, benchmark, seed)."""
    root, auc, language = tmp_path / "runs", {}, {}
    for benchmark in ("tabletop_object", "tabletop_goal"):
        for seed in (10, 11, 12):
            for algo in ("er", "spread"):
                results = synthetic_results(algo, seed, benchmark, first_stage={"key": f"{benchmark}/{seed}"})
                auc[algo, benchmark, seed] = results["metrics"]["auc"]
                language[algo, benchmark, seed] = np.mean(results["drift"]["language"])
                write_run(root, results)
    # ER alone on a block: nothing to pair it with
    write_run(root, synthetic_results("er", 13, "tabletop_goal", first_stage={"key": "goal/13"}))
    return root, auc, language


def test_paired_differences_interval_and_sign_flip_p_match_a_reference(tmp_path: Path) -> None:
    from spread.report.paired import paired_comparisons

    root, auc, language = _paired_root(tmp_path)
    (group,) = group_runs(load_runs([root]).runs, default_config)
    (comparison,) = paired_comparisons(group)
    assert (comparison.a, comparison.b) == ("SPREAD", "ER")  # the later method minus the earlier
    d = np.array([100 * (auc["spread", b, s] - auc["er", b, s])
                  for b in ("tabletop_goal", "tabletop_object") for s in (10, 11, 12)])  # fmt: skip
    stat = comparison.stats["auc"]
    assert comparison.blocks == [
        f"{b} seed {s}" for b in ("tabletop_goal", "tabletop_object") for s in (10, 11, 12)
    ]
    np.testing.assert_allclose(stat.differences, d)
    half = 2.570582 * d.std(ddof=1) / math.sqrt(6)  # t(0.975, 5), from a printed table
    np.testing.assert_allclose(stat.interval, (d.mean() - half, d.mean() + half), rtol=1e-4)
    flips = [abs(sum(x if (mask >> i) & 1 else -x for i, x in enumerate(d))) / 6 for mask in range(64)]
    assert stat.p == pytest.approx(np.mean([f >= abs(d.mean()) - 1e-12 for f in flips]))
    drifts = {f"drift_{m}" for m in ("agentview", "eye_in_hand", "language", "joint", "gripper")}
    assert set(comparison.stats) == {"auc", "nbt", "fwt", "final", "fresh"} | drifts
    expected = [language["spread", b, s] - language["er", b, s]
                for b in ("tabletop_goal", "tabletop_object") for s in (10, 11, 12)]  # fmt: skip
    np.testing.assert_allclose(comparison.stats["drift_language"].differences, expected)


def test_runs_of_other_first_stages_are_not_paired(tmp_path: Path) -> None:
    from spread.report.paired import paired_comparisons

    root = tmp_path / "runs"
    for seed in (10, 11):  # no cache key (older runs): paired by config, seed and first-stage results
        er, spread = synthetic_results("er", seed), synthetic_results("spread", seed)
        spread["success_matrix"][0][0], spread["curves"][0] = er["success_matrix"][0][0], er["curves"][0]
        write_run(root, er)
        write_run(root, spread)
    (group,) = group_runs(load_runs([root]).runs, default_config)
    (comparison,) = paired_comparisons(group)
    assert len(comparison.blocks) == 2
    write_run(root, synthetic_results("er", 12))  # seed 12: the two runs learnt their own first stages
    write_run(root, synthetic_results("spread", 12))
    (group,) = group_runs(load_runs([root]).runs, default_config)
    (comparison,) = paired_comparisons(group)
    assert comparison.blocks == ["tabletop_object seed 10", "tabletop_object seed 11"]


def test_methods_that_never_share_a_first_stage_are_paired_by_seed(tmp_path: Path) -> None:
    """LOTUS learns its own first stage: against ER it is paired by benchmark and seed, labelled so,
    while ER and SPREAD, which share theirs, stay paired by first stage."""
    from spread.report.paired import paired_comparisons

    root, auc = tmp_path / "runs", {}
    for seed in (10, 11):
        for algo in ("er", "spread", "lotus"):
            key = f"{'lotus' if algo == 'lotus' else 'shared'}/{seed}"
            results = synthetic_results(algo, seed, first_stage={"key": key})
            if algo == "lotus":
                results["drift"] = {}  # a hierarchical policy records no drift
            auc[algo, seed] = results["metrics"]["auc"]
            write_run(root, results)
    (group,) = group_runs(load_runs([root]).runs, default_config)
    comparisons = {(c.a, c.b): c for c in paired_comparisons(group)}
    assert comparisons["SPREAD", "ER"].by == "first stage"
    lotus = comparisons["LOTUS", "ER"]  # the paper's order: ER, BUDS, LOTUS, ..., SPREAD
    assert lotus.by == "seed" and lotus.blocks == ["tabletop_object seed 10", "tabletop_object seed 11"]
    expected = [100 * (auc["lotus", s] - auc["er", s]) for s in (10, 11)]
    np.testing.assert_allclose(lotus.stats["auc"].differences, expected)
    assert "drift_agentview" not in lotus.stats and comparisons["SPREAD", "LOTUS"].by == "seed"
    build_report([root], tmp_path / "report", default_config=default_config, figures=False)
    text = (tmp_path / "report" / "report.md").read_text()
    assert "Paired by seed only" in text and "| LOTUS − ER (by seed) | 2 |" in text
    assert "| SPREAD − ER | 2 |" in text  # still in the first-stage table
    (tmp_path / "one").mkdir()  # one seed: the difference alone, no interval and no p
    for algo in ("er", "lotus"):
        write_run(tmp_path / "one", synthetic_results(algo, 10, first_stage={"key": f"{algo}/10"}))
    build_report([tmp_path / "one"], tmp_path / "report1", default_config=default_config, figures=False)
    line = next(x for x in (tmp_path / "report1" / "report.md").read_text().splitlines()
                if x.startswith("| LOTUS − ER (by seed) | 1 |"))  # fmt: skip
    assert "[" not in line and line.endswith("| – |")


def test_report_writes_the_paired_table_figure_and_summary(tmp_path: Path) -> None:
    from spread.report.paired import paired_comparisons

    root, _, _ = _paired_root(tmp_path)
    report = build_report([root], tmp_path / "report", default_config=default_config)
    text = report.index.read_text()
    assert "Paired differences over shared first stages" in text and "| SPREAD − ER | 6 |" in text
    assert "| comparison | blocks | agentview drift | eye_in_hand drift | language drift |" in text
    assert (tmp_path / "report" / "figures" / "paired_auc.png").exists()
    (comparison,) = paired_comparisons(group_runs(load_runs([root]).runs, default_config)[0])
    d = comparison.stats["auc"].differences  # goal 10, 11, 12, then object 10, 11, 12
    assert f"| SPREAD − ER | tabletop_object seed 11 | {d[4]:+.1f} |" in text  # each block's row
    goal = f"{np.mean(d[:3]):+.1f} ({min(d[:3]):+.1f} to {max(d[:3]):+.1f})"
    assert f"| SPREAD − ER | tabletop_goal | 3 | {goal} |" in text  # each benchmark's mean and range
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    (paired,) = summary["groups"][0]["paired"]
    assert (
        paired["auc"]["n"] == 6 and len(paired["auc"]["ci95"]) == 2 and 0 < paired["auc"]["p_sign_flip"] <= 1
    )


def test_an_unwritable_report_out_is_one_line_naming_it(runs_root: Path, capsys) -> None:
    from spread.cli import main

    assert main(["report", str(runs_root), "--out", "/sys/spread-report", "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("spread report: error: cannot write /sys/spread-report:") and "\n" not in err


def test_figures_number_tasks_from_zero_and_label_them_by_instruction(runs_root: Path, monkeypatch) -> None:
    """Tasks and steps are numbered as results.json, spread eval and TensorBoard number them."""
    from spread.report import figures

    saved = []
    monkeypatch.setattr(figures, "_save", lambda fig, out_dir, name: saved.append((name, fig)) or [])
    (group, *_) = group_runs(load_runs([runs_root]).runs, default_config)
    variants = [v for v in group.main_variants() if v.benchmark == "tabletop_object"]
    figures.success_matrix_figure(group, "tabletop_object", variants, Path("unused"))
    figures.curves_figure(group, "tabletop_object", variants, Path("unused"))
    (_, matrix), (name, curves) = saved
    assert [t.get_text() for t in matrix.axes[0].get_xticklabels()][:2] == ["0", "1"]
    # the first panel names the task each step learnt (one stream); the others keep numbers
    assert [t.get_text() for t in matrix.axes[0].get_yticklabels()][:2] == ["0: do task 0", "1: do task 1"]
    assert [t.get_text() for t in matrix.axes[1].get_yticklabels()][:2] == ["0", "1"]
    legend = [t.get_text() for t in curves.axes[len(variants) - 1].get_legend().get_texts()]
    assert name == "curves_tabletop_object" and legend[:2] == ["0: do task 0", "1: do task 1"]
