"""Content digests of the files a run writes: a changed results.json is named, never believed."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from spread.integrity import DIGEST_KEY, content_digest, digest_matches, signed
from spread.results import ResultsError, read_results, write_results
from test_report import synthetic_results

ARCHIVED = Path(__file__).parent.parent / "docs" / "results"


def _flipped(data: bytes, bit: int) -> bytes:
    flipped = bytearray(data)
    flipped[bit // 8] ^= 1 << (bit % 8)
    return bytes(flipped)


def _flip_outcomes(tmp_path: Path, bits) -> tuple[int, int]:
    """(refused, read back unchanged) over the given bit flips of a signed results.json; fails on
    a flip that reads back as other content."""
    original = synthetic_results("spread", 0)
    path = tmp_path / "results.json"
    write_results(path, original)
    clean, content = path.read_bytes(), json.loads(path.read_text())
    refused = unchanged = 0
    for bit in bits:
        path.write_bytes(_flipped(clean, bit))
        try:
            run = read_results(path)
        except ResultsError:
            refused += 1
            continue
        assert run.raw == content, f"bit {bit} changed the content and was read as true"
        unchanged += 1  # a flip in whitespace (space <-> tab, newline...) changes no value
    return refused, unchanged


def test_a_bit_flip_anywhere_is_refused_or_changes_nothing(tmp_path):
    size = len(json.dumps(signed(synthetic_results("spread", 0)), indent=1)) * 8
    bits = random.Random(0).sample(range(size), 3000)
    refused, unchanged = _flip_outcomes(tmp_path, bits)
    assert refused > 0.9 * len(bits)


@pytest.mark.slow
def test_every_bit_flip_is_refused_or_changes_nothing(tmp_path):
    size = len(json.dumps(signed(synthetic_results("spread", 0)), indent=1)) * 8
    _flip_outcomes(tmp_path, range(size))


def test_an_edited_value_is_named_in_one_line(tmp_path):
    path = tmp_path / "results.json"
    write_results(path, synthetic_results("er", 1))
    text = path.read_text()
    assert digest_matches(json.loads(text))
    data = json.loads(text)
    data["metrics"]["auc"] = 0.99  # a plausible number, valid for the schema
    path.write_text(json.dumps(data))
    with pytest.raises(ResultsError, match=f"{DIGEST_KEY}.*changed after it was written") as error:
        read_results(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_the_digest_is_of_the_content_not_its_layout():
    data = synthetic_results("er", 2)
    assert content_digest(json.loads(json.dumps(data, indent=4))) == content_digest(data)
    assert content_digest(signed(data)) == content_digest(data)  # the key itself is left out
    assert digest_matches(data) is None  # written before digests: read as it is


def test_archived_results_without_a_digest_still_read():
    files = sorted(ARCHIVED.rglob("results.json"))[:5]
    assert files and all(read_results(f).complete for f in files)


def test_archiving_re_signs_what_it_rewrites_and_refuses_a_changed_file(tmp_path):
    from test_experiments import load_script

    archive_runs = load_script("archive_runs")
    runs, dest = tmp_path / "runs", tmp_path / "archive"
    run_dir = runs / "tabletop_object" / "er" / "default" / "seed0"
    run_dir.mkdir(parents=True)
    data = synthetic_results("er", 0)
    data["config"].setdefault("data", {})["demo_dir"] = str(runs / "demos")  # made relative by the archive
    write_results(run_dir / "results.json", data)
    archive_runs.archive(runs, dest)
    archived = dest / "tabletop_object" / "er" / "default" / "seed0" / "results.json"
    assert read_results(archived).config["data"]["demo_dir"] == "demos"  # its digest matches
    changed = json.loads((run_dir / "results.json").read_text())
    changed["seed"] = 5
    (run_dir / "results.json").write_text(json.dumps(changed))
    with pytest.raises(archive_runs.ArchiveError, match="changed after it was written"):
        archive_runs.archive(runs, tmp_path / "archive2")


def test_the_same_command_restores_a_changed_results_json_from_the_checkpoint(tmp_path):
    from spread.training import run_training

    out, overrides = tmp_path / "run", [f"data.demo_dir={tmp_path / 'demos'}", "log.tensorboard=false"]
    run_training("tabletop_object", "er", 0, out, "smoke", overrides)
    written = (out / "results.json").read_text()
    changed = json.loads(written)
    changed["metrics"]["auc"] = 0.99
    (out / "results.json").write_text(json.dumps(changed))
    run_training("tabletop_object", "er", 0, out, "smoke", overrides)
    assert (out / "results.json").read_text() == written
