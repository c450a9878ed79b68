"""Regenerate the example figures in docs/images/report/ from SYNTHETIC runs.

    python experiments/example_figures.py

The runs are the schema-correct fixtures of tests/test_report.py (made-up success matrices in
which each method keeps a fixed fraction of a task per later step), so the figures show what
`spread report` draws, not measured results. Measured figures come from `spread quickstart` or
experiments/validate_pipeline.sh.
"""

from __future__ import annotations

import copy
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import test_report as fixtures  # noqa: E402
from spread.report import build_report  # noqa: E402

FIGURES = ("success_per_step", "nbt_per_step", "success_matrix", "drift_radar", "ablation")


def main() -> None:
    fixtures.K = 5
    with tempfile.TemporaryDirectory() as tmp:
        runs = Path(tmp) / "runs"
        for algo in ("sequential", "er", "spread"):
            for seed in range(3):
                fixtures.write_run(runs, fixtures.synthetic_results(algo, seed, "tabletop_object"))
        for seed in range(3):
            config = copy.deepcopy(fixtures.BASE_CONFIG)
            config["algo"]["lambda_image"] = 0.0
            results = fixtures.synthetic_results("spread", seed, "tabletop_object", config=config)
            fixtures.write_run(runs, results, tag="algo.lambda_image=0")
        report = build_report([runs], Path(tmp) / "report", default_config=fixtures.default_config)
        target = ROOT / "docs" / "images" / "report"
        target.mkdir(parents=True, exist_ok=True)
        for path in report.groups[0].files:
            if path.suffix == ".png" and path.name.startswith(FIGURES):
                shutil.copy(path, target / path.name)
                print(target / path.name)


if __name__ == "__main__":
    main()
