"""The `spread` dispatcher: help, version, unknown commands, and the installation smoke check."""

import pytest

from spread import __version__
from spread.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == __version__


def test_unknown_command_names_the_choices(capsys):
    with pytest.raises(SystemExit) as err:
        main(["trian"])
    assert err.value.code == 2
    assert "unknown command 'trian'" in capsys.readouterr().err


def test_every_command_module_has_the_dispatch_interface():
    import importlib

    for module_name, _ in COMMANDS.values():
        module = importlib.import_module(module_name)
        assert callable(module.add_arguments) and callable(module.run), module_name


def test_the_pre_release_command_names_are_gone(capsys):
    """demo, demos and smoke were renamed before any release: no alias is kept for them."""
    for old in ("demo", "demos", "smoke"):
        with pytest.raises(SystemExit) as done:
            main([old])
        assert done.value.code == 2 and f"unknown command {old!r}" in capsys.readouterr().err


def test_selftest_renders_and_steps_the_default_benchmark(capsys):
    assert main(["selftest"]) == 0
    out = capsys.readouterr().out
    assert "tabletop_object: 10 tasks" in out and "10 env steps OK" in out


def test_overrides_may_come_before_later_options(monkeypatch, capsys):
    import spread.training.trainer

    seen = {}

    def run_training(benchmark, algo, seed, out, preset, overrides, **kwargs):
        seen.update(preset=preset, overrides=list(overrides))
        metrics = dict.fromkeys(("fwt", "nbt", "auc"), 0.0)
        return {"benchmark": benchmark, "algo": algo, "seed": seed, "metrics": metrics}

    monkeypatch.setattr(spread.training.trainer, "run_training", run_training)
    argv = ["train", "--benchmark", "tabletop_object", "--algo", "er", "--out", "run", "data.n_demos=2",
            "--preset", "smoke", "algo.rank=4"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    assert seen == {"preset": "smoke", "overrides": ["data.n_demos=2", "algo.rank=4"]}


def test_print_config_is_the_resolved_config_and_writes_nothing(tmp_path, capsys):
    import json

    from spread.training.config import resolve_config

    out = tmp_path / "run"
    argv = ["train", "--benchmark", "tabletop_goal", "--algo", "spread", "--out", str(out)]
    argv += ["--preset", "long"]
    assert main([*argv, "--print-config", "algo.rank=32"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == resolve_config("tabletop_goal", "spread", 0, "long", ["algo.rank=32"]).to_dict()
    assert printed["algo"]["rank"] == 32 and not out.exists()
    assert main([*argv, "--print-config", "eval.every=0"]) == 2  # validated like a run
    assert "eval.every=0 is out of range" in capsys.readouterr().err


def test_train_help_documents_every_config_key(capsys):
    import dataclasses

    from spread.training.config import RunConfig

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    for section in dataclasses.fields(RunConfig):
        value = getattr(RunConfig(), section.name)
        if dataclasses.is_dataclass(value):
            for f in dataclasses.fields(value):
                if section.name != "algo" or f.name != "name":
                    key = f"\n    {section.name}.{f.name}="  # a line of its own, indented
                    assert key in text, key
                    line = text[text.index(key) + 1 :].split("\n")[0]
                    assert ": " in line, f"{key.strip()} has no help text"
