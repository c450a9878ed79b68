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


def test_the_old_command_names_still_run_and_say_the_new_one(capsys):
    from spread.cli import ALIASES

    assert set(ALIASES.values()) <= set(COMMANDS)
    assert main(["smoke"]) == 0
    captured = capsys.readouterr()
    assert "now `spread selftest`" in captured.err and "10 env steps OK" in captured.out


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
