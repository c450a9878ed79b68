"""A seeded random fuzz of the command line and the config (issue 38: find the rest by machine).

Every case runs ``spread.cli.main(argv)`` in this process on random keys (the config's valid dotted
keys, misspelt ones, unknown ones), values of every type (huge, negative, NaN, inf, -0.0, empty,
unicode, paths, booleans written every way, JSON), and paths that are files, missing, under a file,
read-only or on a full disk, for ``train --print-config`` (and ``train`` where it must refuse before
training), ``eval`` on damaged run folders, ``record`` with bad options, ``report`` on damaged
results and ``sweep --dry-run`` with random grids.

The contract, for every case:

* no traceback, on stdout or stderr, and no exception out of ``main``;
* exit status 0, or 2 with exactly one error line on stderr, ``spread[ <cmd>]: error: <message>``.

Lines that are not errors may come before that line: the project's one-line warnings
(``warning: ...``) and argparse's usage. A usage error
(argparse: unknown option, bad choice, missing required option) prints its usage, which wraps over
several lines for a command with many options, then one ``spread <cmd>: error: ...`` line, and exits 2
(``SystemExit(2)``, which ``main`` lets through): that is accepted as the one-line contract, since the
error itself is one line and the usage is argparse's help, not a second message.

A ``--print-config`` that exits 0 must print one JSON config that loads back and validates.

``SPREAD_FUZZ_SEED`` changes the seed (default 38) and ``SPREAD_FUZZ_CASES`` the number of cases of the
default test; case ``i`` of a seed is the same on every run (its generator is seeded by both), and a
failure names it. The ``slow`` variant runs 3000 cases.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import io
import json
import os
import random
import re
import shutil
import subprocess
import time
import traceback
import typing
from pathlib import Path

import pytest

from spread.cli import main

SEED = int(os.environ.get("SPREAD_FUZZ_SEED", "38"))
N_CASES = int(os.environ.get("SPREAD_FUZZ_CASES", "150"))
N_SLOW_CASES = 3000
GOLDEN = Path(__file__).parent / "golden"

ERROR_LINE = re.compile(r"^spread( [a-z]+)?: error: \S")


class WorkStarted(AssertionError):
    """A case that should have been refused started real work (training, recording, a sweep)."""


# ----------------------------------------------------------------------------------- the config's keys


def config_keys() -> dict[str, tuple[typing.Any, dataclasses.Field]]:
    """Every dotted key of RunConfig -> (its declared type, its field)."""
    from spread.training.config import RunConfig

    keys = {}
    top = typing.get_type_hints(RunConfig)
    defaults = RunConfig()
    for f in dataclasses.fields(RunConfig):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            hints = typing.get_type_hints(type(value))
            for g in dataclasses.fields(value):
                keys[f"{f.name}.{g.name}"] = (hints[g.name], g)
        else:
            keys[f.name] = (top[f.name], f)
    return keys


BOOL_WORDS = ["1", "0", "true", "false", "True", "FALSE", "yes", "no", "Yes", "NO", "on", "off", "ON", "Off",
              "y", "n", "t", "f", "2", "-1", "", " true", "truee", "ja", "null", "None"]  # fmt: skip
INT_WORDS = ["0", "1", "-1", "2", "7", "+5", " 7 ", "1_000", "10" * 15, str(10**30), str(-(10**30)), "1e3",
             "3.0", "0x10", "0b1", "٣", "１２", "", "nan", "inf", "-0", "9" * 400, "2147483648"]  # fmt: skip
FLOAT_WORDS = ["0", "0.5", "1", "-1", "-0.0", "0.0", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e308",
               "1e309", "-1e308", "5e-324", "1e-320", "1e30", "1_0.5", "0x1p3", "１.５", "", ".", "1e",
               "3", str(10**30)]  # fmt: skip
STR_WORDS = ["", " ", "x", "日本語", "ü", "🤖", "a" * 300, "cpu", "cuda", "cuda:", "cuda:0", "cuda:-1",
             "cuda:x", "auto", "mps", "/tmp", "../..", "~", "$HOME", "a=b", "=", "-", "--", "-x", "null",
             "[1, 2]",
             '{"a": 1}', "\t", "minilm", "bert", "clip"]  # fmt: skip
ANY_WORDS = sorted({*BOOL_WORDS, *INT_WORDS, *FLOAT_WORDS, *STR_WORDS, "[]", "{}", "[[[]]]", '"quoted"',
                    "true false", "1 2", "'", '"', "\\", "%s", "{0}", "a,b", "0-9", "9-0"})  # fmt: skip


def typed_word(rng: random.Random, declared: typing.Any, f: dataclasses.Field) -> str:
    """A value for a key of type ``declared``: near its range or choices, often just past them."""
    from spread.algos import settings as algo_settings

    choices = algo_settings.choices(declared)
    if choices is not None:
        word = str(rng.choice(choices))
        return rng.choice([word, word, word.upper(), word + " ", word[:-1], "x" + word, ""])
    if declared is bool:
        return rng.choice(BOOL_WORDS)
    bounds = algo_settings.value_range(f) if f.metadata else None
    near: list[str] = []
    if bounds is not None:
        for edge in bounds[:2]:
            if edge is not None:
                near += [str(edge), str(edge - 1), str(edge + 1)]
                if declared is float:
                    near += [str(edge - 1e-12), str(edge + 1e-12)]
    if declared is int:
        return rng.choice(near + INT_WORDS) if near and rng.random() < 0.5 else rng.choice(INT_WORDS)
    if declared is float:
        return rng.choice(near + FLOAT_WORDS) if near and rng.random() < 0.5 else rng.choice(FLOAT_WORDS)
    return rng.choice(STR_WORDS)


def misspell(rng: random.Random, key: str) -> str:
    i = rng.randrange(len(key))
    return rng.choice([
        key[:i] + key[i + 1 :],  # a letter dropped
        key[:i] + key[i] * 2 + key[i + 1 :],  # doubled
        key[:i] + key[i + 1 : i + 2] + key[i : i + 1] + key[i + 2 :],  # swapped
        key.upper(),
        key.replace(".", "_"),
        key.replace(".", ".."),
        key + ".",
        "." + key,
        key + ".x",
        key.rsplit(".", 1)[-1],  # the leaf alone
        key.split(".")[0],  # the section alone
        "algo." + key.rsplit(".", 1)[-1],  # under another section
        key.replace("_", "-"),
    ])  # fmt: skip


def random_override(rng: random.Random, keys: dict) -> str:
    key = rng.choice(list(keys))
    declared, f = keys[key]
    roll = rng.random()
    if roll < 0.55:
        return f"{key}={typed_word(rng, declared, f)}"
    if roll < 0.7:
        return f"{key}={rng.choice(ANY_WORDS)}"
    if roll < 0.85:
        return f"{misspell(rng, key)}={typed_word(rng, declared, f)}"
    unknown = rng.choice(["foo", "algo.foo", "x.y.z", "ålgo.rank", "", " ", "1algo", "algo rank", "-x",
                          "--rank", "algo.", ".", "_", "algo.rank.rank", "train.lr.x", "__class__",
                          "algo.__dict__", "to_dict", "data", "algo"])  # fmt: skip
    return rng.choice([f"{unknown}={rng.choice(ANY_WORDS)}", unknown, key, f"{key}", f"{key}==1", f"={key}"])


# ----------------------------------------------------------------------------------- files and folders


def garbage_bytes(rng: random.Random, valid: bytes = b"") -> bytes:
    roll = rng.randrange(12)
    if roll == 0:
        return b""
    if roll == 1:
        return rng.choice([b"{", b"}", b"null", b"[]", b'"x"', b"0", b"NaN", b"true", b"{}", b"[{}]"])
    if roll == 2:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
    if roll == 3:
        return b"\xff\xfe\x00garbage"
    if roll == 4:  # deeper than the JSON decoder recurses
        return rng.choice([b"[" * 100_000, b'{"a":' * 50_000, b"[" * 100_000 + b"]" * 100_000])
    if roll in (5, 6) and valid:  # torn: a write cut short
        return valid[: rng.randrange(len(valid))]
    if roll in (7, 8) and valid:  # a flipped byte
        data = bytearray(valid)
        i = rng.randrange(len(data))
        data[i] ^= 1 << rng.randrange(8)
        return bytes(data)
    return rng.choice([b"\x00" * 16, "日本語".encode(), b"1e999", b'"\\ud800"', b"[1, 2, 3]"])


JUNK: list[typing.Any] = [None, True, False, 0, -1, 1, 2, 10**30, -(10**30), 1.5, -0.0, 1e308, -1e308,
                          float("nan"), float("inf"), float("-inf"), "", "x", "日本語", "../..", "\x00", [],
                          {}, [None], [[]], {"": None}, "NaN", "1e309", [0, 1], {"a": [1]}]  # fmt: skip


def _slots(obj: typing.Any, out: list, depth: int = 0) -> None:
    """(container, key) of every value inside ``obj``, up to a few thousand."""
    if len(out) > 4000 or depth > 20:
        return
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for key, value in items:
        out.append((obj, key))
        _slots(value, out, depth + 1)


def mutate(rng: random.Random, obj: typing.Any, n: int) -> typing.Any:
    """``obj`` (JSON data) with ``n`` random changes: values replaced, keys dropped or added, lists cut."""
    for _ in range(n):
        slots: list = []
        _slots(obj, slots)
        if not slots or rng.random() < 0.02:
            return rng.choice(JUNK)
        container, key = rng.choice(slots)
        op = rng.randrange(6)
        if op == 0 and isinstance(container, dict):
            del container[key]
        elif op == 1 and isinstance(container, dict):
            container[rng.choice(["extra", "", "日本", key + "_", "0"])] = rng.choice(JUNK)
        elif op == 2 and isinstance(container, list):
            del container[key:]
        elif op == 3 and isinstance(container, list):
            container.append(rng.choice([*JUNK, container[key]]))
        elif op == 4:
            container[key] = [container[key]] if rng.random() < 0.5 else {"v": container[key]}
        else:
            container[key] = rng.choice(JUNK)
    return obj


def json_file(rng: random.Random, path: Path, valid: typing.Any | None) -> None:
    """``path`` as a valid copy of ``valid``, a mutated one, or garbage."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(valid, indent=1).encode() if valid is not None else b""
    roll = rng.random()
    if valid is not None and roll < 0.3:
        path.write_bytes(text)
    elif valid is not None and roll < 0.75:
        data = mutate(rng, json.loads(text), rng.randint(1, 4))
        if rng.random() < 0.5 and isinstance(data, dict):
            from spread.integrity import DIGEST_KEY, signed

            data.pop(DIGEST_KEY, None)
            with contextlib.suppress(Exception):  # a value the digest cannot encode: left unsigned
                data = signed(data)
        path.write_bytes(json.dumps(data).encode())
    else:
        path.write_bytes(garbage_bytes(rng, text))


class World:
    """The paths the cases draw from, made once: a file, a missing folder, a read-only place, a full disk."""

    def __init__(self, root: Path):
        self.root = root
        self.file = root / "a_file"
        self.file.write_text("not a folder\n")
        self.readonly: list[Path] = []
        for candidate in (Path("/sys/spread-fuzz"), Path("/proc/spread-fuzz")):
            # root's writes ignore chmod, so a read-only place is one the kernel refuses to anyone
            try:
                candidate.mkdir()
            except OSError:
                self.readonly.append(candidate)
            else:  # pragma: no cover - a kernel that lets us write there: not read-only
                candidate.rmdir()
        self.patched_disk = root / "full_disk_patched"  # writes under it fail with ENOSPC (full_disk())
        self.patched_disk.mkdir()
        self.tmpfs: Path | None = None
        self.cases = 0

    def mount_full_tmpfs(self) -> None:
        """A real full disk where a tmpfs can be mounted (root with CAP_SYS_ADMIN), else none."""
        target = self.root / "full_disk_tmpfs"
        target.mkdir()
        if shutil.which("mount") is None or os.geteuid() != 0:
            return
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k,nr_inodes=32", "tmpfs", str(target)],
                              capture_output=True)  # fmt: skip
        if done.returncode != 0:
            return
        self.tmpfs = target
        with contextlib.suppress(OSError):  # every block
            with open(target / "filler", "wb") as handle:
                while True:
                    handle.write(b"\0" * 4096)
                    handle.flush()
        for i in range(64):  # every inode
            try:
                (target / f"f{i}").touch()
            except OSError:
                break

    def unmount(self) -> None:
        if self.tmpfs is not None:
            subprocess.run(["umount", "-l", str(self.tmpfs)], capture_output=True)

    def fresh(self, name: str = "case") -> Path:
        self.cases += 1
        folder = self.root / f"{name}{self.cases}"
        folder.mkdir()
        return folder

    def bad_path(self, rng: random.Random, case: Path) -> str:
        """A folder no command can write into: a file, under a file, read-only, full, a name too long."""
        options = [
            str(self.file),
            str(self.file / "sub"),
            str(self.file / "sub" / "deeper"),
            str(self.patched_disk / "out"),
            str(case / ("n" * 300)),  # a name longer than the file system's limit
        ]
        options += [str(p / "out") for p in self.readonly]
        if self.tmpfs is not None:
            options += [str(self.tmpfs / "out"), str(self.tmpfs / "filler")]
        return rng.choice(options)

    def path(self, rng: random.Random, case: Path) -> str:
        """A path for an option: new, existing, missing, odd, or one of ``bad_path``'s."""
        if rng.random() < 0.5:
            return self.bad_path(rng, case)
        return rng.choice([str(case / "missing" / "deeper"), str(case / "日本語 out"), str(case / "new"),
                           str(case), "", "."])  # fmt: skip


@contextlib.contextmanager
def full_disk(root: Path):
    """Writes under ``root`` fail with ENOSPC (a full disk, simulated for every file system)."""
    import builtins

    real_open, real_os_open, real_mkdir = io.open, os.open, os.mkdir
    prefix = str(root)

    def under(path) -> bool:
        try:
            return os.path.abspath(os.fspath(path)).startswith(prefix)
        except TypeError:  # a file descriptor
            return False

    def enospc(path):
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))

    def fake_open(file, mode="r", *args, **kwargs):
        if under(file) and any(c in mode for c in "wax+"):
            raise enospc(file)
        return real_open(file, mode, *args, **kwargs)

    def fake_os_open(path, flags, *args, **kwargs):
        if under(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            raise enospc(path)
        return real_os_open(path, flags, *args, **kwargs)

    def fake_mkdir(path, *args, **kwargs):
        if under(path):
            raise enospc(path)
        return real_mkdir(path, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(builtins, "open", fake_open)
        patch.setattr(io, "open", fake_open)
        patch.setattr(os, "open", fake_os_open)
        patch.setattr(os, "mkdir", fake_mkdir)
        yield


# ----------------------------------------------------------------------------------- the cases


def _names():
    from spread.benchmarks import BENCHMARK_NAMES
    from spread.training.config import PRESET_NAMES, algo_names

    return list(BENCHMARK_NAMES), list(algo_names()), list(PRESET_NAMES)


def _intermix(rng: random.Random, options: list[list[str]], positionals: list[str]) -> list[str]:
    """Options (each its flag and value) and positionals in a random order, as a user may type them."""
    parts = [list(o) for o in options] + [[p] for p in positionals]
    rng.shuffle(parts)
    return [word for part in parts for word in part]


def _bad_name(rng: random.Random, names: list[str]) -> str:
    return (
        rng.choice(names) if rng.random() < 0.75 else rng.choice(["", "nope", names[0].upper(), "日本", "-x"])
    )


def train_case(rng: random.Random, world: World, keys: dict) -> list[str]:
    benchmarks, algos, presets = _names()
    case = world.fresh("train")
    print_config = rng.random() < 0.85
    options = [["--benchmark", _bad_name(rng, benchmarks)], ["--algo", _bad_name(rng, algos)]]
    if rng.random() < 0.8:
        options.append(["--preset", _bad_name(rng, presets)])
    if rng.random() < 0.5:
        options.append(["--seed", rng.choice(INT_WORDS)])
    if rng.random() < 0.1:
        options.append(["--first-stage-cache", world.path(rng, case)])
    if print_config:
        options.append(["--print-config"])
        options.append(["--out", world.path(rng, case)])
        if rng.random() < 0.1:
            options.append(["--force"])
    else:  # without --print-config it must refuse before it trains: no --out, or one it cannot use
        if rng.random() < 0.8:
            if rng.random() < 0.3:  # a folder holding something that is not this run's config
                out = case / "other_run"
                json_file(rng, out / "config.json", {"seed": 1})
            else:
                out = Path(world.bad_path(rng, case))
            options.append(["--out", str(out)])
    if rng.random() < 0.03:
        options.append([rng.choice(["--help", "-h", "--bogus", "--print-config=1", "--seed"])])
    overrides = [random_override(rng, keys) for _ in range(rng.choice([0, 0, 1, 1, 1, 2, 3, 5, 12]))]
    return ["train", *_intermix(rng, options, overrides)]


def _valid_run(rng: random.Random) -> tuple[dict, dict, dict]:
    """(config.json, results.json, policies/stage_k/config.json) of a small finished run."""
    from spread.training.config import make_preset
    from spread.training.trainer import build_policy_config

    golden = json.loads(rng.choice(sorted(GOLDEN.glob("smoke_*.json"))).read_text())
    cfg = make_preset("smoke", golden["benchmark"], golden["algo"], golden["seed"])
    golden["config"] = cfg.to_dict()
    policy = build_policy_config(cfg, 7, 2, 384).to_dict()
    return cfg.to_dict(), golden, policy


def run_folder(rng: random.Random, world: World, case: Path) -> Path:
    """A run folder for `spread eval`: config, results and policies each valid, damaged or absent."""
    config, results, policy = _valid_run(rng)
    run = case / "run"
    run.mkdir()
    if rng.random() < 0.85:
        json_file(rng, run / "config.json", config)
    if rng.random() < 0.75:
        json_file(rng, run / "results.json", results)
    stages = rng.choice([[], [0], [1], [0, 1], [5], ["x"], ["01"]])
    for k in stages:
        folder = run / "policies" / f"stage_{k}"
        folder.mkdir(parents=True)
        if rng.random() < 0.8:
            (folder / "model.safetensors").write_bytes(
                garbage_bytes(rng, b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
            )
        if rng.random() < 0.8:
            json_file(rng, folder / "config.json", policy)
    roll = rng.random()
    if roll < 0.6 or not stages:
        return run
    if roll < 0.8:
        return run / "policies" / f"stage_{stages[0]}"
    return rng.choice([run / "config.json", run / "policies", Path(world.path(rng, case))])


def eval_case(rng: random.Random, world: World, keys: dict) -> list[str]:
    benchmarks, _, _ = _names()
    case = world.fresh("eval")
    policy = run_folder(rng, world, case) if rng.random() < 0.9 else Path(world.path(rng, case))
    ids = ["0", "1", "0-9", "0,2,5-7", "9-0", "-1", "x", "", "0-", "1,,2", "10**30", str(10**30), "3-3",
           "0-99999", "٣", " 1 "]  # fmt: skip
    options = []
    if rng.random() < 0.4:
        options.append(["--benchmark", _bad_name(rng, benchmarks)])
    if rng.random() < 0.3:
        options.append(["--tasks", rng.choice(ids)])
    if rng.random() < 0.4:
        options.append(["--init-states", rng.choice(["official", "heldout", "Official", *ids])])
    for flag in ("--episodes", "--workers", "--max-steps"):
        if rng.random() < 0.25:
            options.append([flag, rng.choice(INT_WORDS)])
    if rng.random() < 0.3:
        options.append(
            ["--device", rng.choice(["cpu", "cuda", "auto", "cuda:7", "tpu", "", "cuda:x", "meta"])]
        )
    if rng.random() < 0.4:
        options.append(["--out", world.path(rng, case)])
    for flag in ("--videos", "--no-progress"):
        if rng.random() < 0.3:
            options.append([flag])
    return ["eval", *_intermix(rng, options, [str(policy)] if rng.random() < 0.97 else [])]


def record_case(rng: random.Random, world: World, keys: dict) -> list[str]:
    """Always at least one option that must be refused before recording starts."""
    benchmarks, _, _ = _names()
    case = world.fresh("record")
    values = {
        "--benchmark": rng.choice(benchmarks[:3]),
        "--out": str(case / "demos"),
        "--num-demos": rng.choice(["1", "2", "50"]),
    }
    bad = {
        "--benchmark": lambda: rng.choice(["", "nope", "TABLETOP_OBJECT", "libero", "日本", "-x"]),
        "--out": lambda: world.bad_path(rng, case),
        "--num-demos": lambda: rng.choice(["0", "-1", "-5", str(-(10**30)), "x", "", "1.5", "nan"]),
        "--tasks": lambda: rng.choice(["99", "10", "-1", "0,99", "x", "0,,x", str(10**30), "1.5"]),
        "--workers": lambda: rng.choice(["-1", "-2", "x", "1.5", str(-(10**30))]),
        "--image-size": lambda: rng.choice(["0", "7", "-8", "x", "", "nan"]),
        "--seed": lambda: rng.choice(["x", "1.5", ""]),
    }
    for flag in rng.sample(list(bad), rng.randint(1, 3)):
        values[flag] = bad[flag]()
    if "--seed" not in values and rng.random() < 0.5:
        values["--seed"] = rng.choice(INT_WORDS)
    options = [[flag, value] for flag, value in values.items()]
    if rng.random() < 0.05:  # a required option left out: argparse's usage error
        options.pop(rng.randrange(2))
    options.append(["--no-progress"])
    return ["record", *_intermix(rng, options, [])]


def report_case(rng: random.Random, world: World, keys: dict) -> list[str]:
    case = world.fresh("report")
    runs = case / "runs"
    for i in range(rng.randint(0, 4)):
        _config, results, _policy = _valid_run(rng)
        folder = runs / f"r{i}" / rng.choice(["", "nested"])
        json_file(rng, folder / "results.json", results)
        if rng.random() < 0.2:  # a spread eval of this run
            json_file(rng, folder / "eval" / "e" / "eval.json", {"tasks": [], "benchmark": "tabletop_object"})
    run_dirs = [str(runs)] if rng.random() < 0.7 else []
    run_dirs += [world.path(rng, case) for _ in range(rng.choice([0, 0, 1, 2]))]
    if not run_dirs and rng.random() < 0.9:
        run_dirs = [str(runs)]
    options = [["--out", world.path(rng, case) if rng.random() < 0.5 else str(case / "report")]]
    if rng.random() < 0.85:
        options.append(["--no-figures"])
    if rng.random() < 0.3:
        options.append(["--strict"])
    return ["report", *_intermix(rng, options, run_dirs)]


def sweep_case(rng: random.Random, world: World, keys: dict) -> list[str]:
    benchmarks, algos, presets = _names()
    case = world.fresh("sweep")
    options: list[list[str]] = [["--dry-run"]]
    grid: dict[str, typing.Any] = {}
    for key in ("benchmarks", "algos", "seeds", "preset", "overrides", "variants"):
        if rng.random() < 0.7:
            if key == "benchmarks":
                grid[key] = (
                    rng.sample(benchmarks, rng.randint(1, 2)) if rng.random() < 0.8 else rng.choice(JUNK)
                )
            elif key == "algos":
                grid[key] = rng.sample(algos, rng.randint(1, 3)) if rng.random() < 0.8 else rng.choice(JUNK)
            elif key == "seeds":
                grid[key] = rng.choice(
                    [[0], [0, 1], 3, 0, -1, [0, 0], [-1], ["0"], [True], 10**30, [10**30], [], 1.5]
                )
            elif key == "preset":
                grid[key] = rng.choice([*presets, "nope", 3, None, ["quick"]])
            elif key == "overrides":
                grid[key] = [random_override(rng, keys) for _ in range(rng.randint(0, 3))]
                if rng.random() < 0.15:
                    grid[key] = rng.choice(JUNK)
            else:
                grid[key] = [rng.choice([
                    [random_override(rng, keys)],
                    {"overrides": [random_override(rng, keys)], "algos": rng.sample(algos, 1)},
                    {"overrides": rng.choice(JUNK)},
                    {"benchmarks": rng.choice(JUNK)},
                    {"nope": 1},
                    rng.choice(JUNK),
                ]) for _ in range(rng.randint(1, 3))]  # fmt: skip
    if rng.random() < 0.5:
        name = case / rng.choice(["grid.json", "grid.yaml", "grid.yml", "grid"])
        if rng.random() < 0.8:
            name.write_text(json.dumps(grid))  # JSON is YAML too
        else:
            name.write_bytes(garbage_bytes(rng, json.dumps(grid).encode()))
        options.append(["--grid", str(name) if rng.random() < 0.9 else world.path(rng, case)])
    else:
        for key, flag in (("benchmarks", "--benchmarks"), ("algos", "--algos")):
            if key in grid and isinstance(grid[key], list) and grid[key]:
                options.append([flag, *map(str, grid[key])])
        if rng.random() < 0.5:
            options.append(["--seeds", *rng.sample(INT_WORDS[:6] + ["x", "-1"], rng.randint(1, 3))])
        if rng.random() < 0.4:
            options.append(["--preset", _bad_name(rng, presets)])
        for _ in range(rng.choice([0, 0, 1, 2])):
            options.append(["--override", random_override(rng, keys)])
        for _ in range(rng.choice([0, 0, 1, 2])):
            words = " ".join(random_override(rng, keys) for _ in range(rng.randint(1, 2)))
            options.append(["--variant", rng.choice([words, "default", "", " "])])
    if rng.random() < 0.6:
        out = world.path(rng, case) if rng.random() < 0.6 else str(case / "out")
        if rng.random() < 0.3:  # a sweep folder whose runs hold damaged files
            root = case / "swept"
            b, a = rng.choice(benchmarks[:3]), rng.choice(algos)
            json_file(rng, root / b / a / "seed0" / "sweep_request.json",
                      {"benchmark": b, "algo": a, "seed": 0, "preset": "quick", "overrides": []})  # fmt: skip
            json_file(rng, root / b / a / "seed0" / "results.json", _valid_run(rng)[1])
            out = str(root)
        options.append(["--out", out])
    if rng.random() < 0.2:
        options.append(["--backend", rng.choice(["auto", "ray", "sequential", "nope"])])
    if rng.random() < 0.1:
        options.append(["--force"])
    return ["sweep", *_intermix(rng, options, [])]


def top_level_case(rng: random.Random, world: World, keys: dict) -> list[str]:
    return rng.choice([
        [], ["--help"], ["--version"], ["trian"], [""], ["-x"], ["日本"], ["train"], ["eval"], ["record"],
        ["report"], ["sweep"], ["demos", "--benchmark", "nope", "--out", str(world.file)],
        ["TRAIN", "--print-config"], ["--version", "x"],
    ])  # fmt: skip


CASES = [(train_case, 40), (eval_case, 18), (record_case, 12), (report_case, 14), (sweep_case, 14),
         (top_level_case, 2)]  # fmt: skip


# ----------------------------------------------------------------------------------- the contract


def contract_problems(argv: list[str], status: typing.Any, out: str, err: str) -> list[str]:
    """What in one outcome breaks the contract (the module docstring's); [] when it holds."""
    problems = []
    if "Traceback" in err or "Traceback" in out:
        problems.append("a traceback")
    if status not in (0, 2):
        problems.append(f"exit status {status!r}, not 0 or 2")
    if status == 2:
        lines = [line for line in err.splitlines() if line.strip()]
        errors = [line for line in lines if ERROR_LINE.match(line)]
        if len(errors) != 1 or not lines or lines[-1] != errors[0]:
            problems.append(f"{len(errors)} error lines, not one that ends stderr")
        else:
            before = lines[:-1]
            if before and before[0].startswith("usage: "):  # argparse's: the usage, wrapped
                before = [line for line in before[1:] if not line.startswith(" ")]
            others = [line for line in before if not line.startswith("warning: ")]
            if others:
                problems.append(f"lines besides the error: {others[:3]}")
    if status == 0 and argv[:1] == ["train"] and "--print-config" in argv and out.strip():
        if "usage:" not in out:  # --help, not a config
            from spread.training.config import from_dict, validate

            try:
                validate(from_dict(json.loads(out)))
            except Exception as exc:  # noqa: BLE001 - any failure is the finding
                problems.append(f"--print-config printed a config that does not load back: {exc!r}")
    return problems


def _signature(problems: list[str], detail: list[str]) -> str:
    """The last source line of a traceback and its exception's type, or the first problem."""
    frames = [line.strip() for line in detail if line.strip().startswith('File "')]
    kind = detail[-1].split(":", 1)[0] if detail else ""
    return f"{frames[-1] if frames else problems[0]} {kind}"


def run_case(argv: list[str], capsys) -> tuple[typing.Any, str, str, str | None]:
    """(exit status, stdout, stderr, the escaped exception's traceback or None)."""
    escaped = None
    try:
        status = main(list(argv))
    except SystemExit as exc:  # argparse
        status = exc.code
    except BaseException:  # noqa: BLE001 - the finding
        status, escaped = None, traceback.format_exc()
    captured = capsys.readouterr()
    return status, captured.out, captured.err, escaped


def _guard_work(monkeypatch) -> None:
    """Fail a case that starts the work it should refuse, instead of training or recording for real."""
    import numpy as np

    import spread.commands.eval as eval_cli
    import spread.data.demos as demos
    import spread.sweep as sweep
    from spread.training.trainer import Trainer

    def started(what):
        def refuse(*args, **kwargs):
            raise WorkStarted(f"{what} started")

        return refuse

    monkeypatch.setattr(Trainer, "run", started("training"))
    monkeypatch.setattr(demos, "record_task", started("recording"))
    monkeypatch.setattr(demos, "ProcessPoolExecutor", started("a recording pool"))
    monkeypatch.setattr(sweep, "run_sweep", started("a sweep"))
    # the sentence encoder is slow to load and not what is tested: its embeddings, faked
    monkeypatch.setattr(eval_cli, "embeddings_for", lambda cfg, bench, tasks, order: {
        k: np.zeros((1, 384), dtype=np.float32) for k in tasks
    })  # fmt: skip


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    world = World(tmp_path_factory.mktemp("fuzz"))
    world.mount_full_tmpfs()
    yield world
    world.unmount()


def fuzz(n_cases: int, world: World, capsys, monkeypatch) -> None:
    monkeypatch.delenv("SPREAD_DEBUG", raising=False)
    monkeypatch.chdir(world.root)  # restored at the end; each case runs in a folder of its own
    _guard_work(monkeypatch)
    keys = config_keys()
    makers = [maker for maker, weight in CASES for _ in range(weight)]
    failures: dict[str, list[str]] = {}  # by where and what: one example of each, and how many
    statuses: dict[str, dict[typing.Any, int]] = {}
    started = time.perf_counter()
    for i in range(n_cases):
        rng = random.Random(f"{SEED}:{i}")
        os.chdir(world.fresh("cwd"))  # "", "." and relative defaults (report's `report`): empty, its own
        maker = rng.choice(makers)
        argv = maker(rng, world, keys)
        patched = any(str(world.patched_disk) in word for word in argv)
        with full_disk(world.patched_disk) if patched else contextlib.nullcontext():
            status, out, err, escaped = run_case(argv, capsys)
        problems = contract_problems(argv, status, out, err)
        if escaped is not None:
            problems.insert(0, "an exception escaped main")
        name = argv[0] if argv else "-"
        statuses.setdefault(name, {}).setdefault(status, 0)
        statuses[name][status] += 1
        if problems:
            detail = (escaped or err).strip().splitlines()
            failures.setdefault(_signature(problems, detail), []).append(
                f"case {i} (SPREAD_FUZZ_SEED={SEED}): {'; '.join(problems)}\n  argv: {argv!r}\n"
                + "\n".join("    " + line for line in detail[-8:])
            )
    elapsed = time.perf_counter() - started
    summary = ", ".join(f"{name} {dict(sorted(s.items(), key=str))}" for name, s in sorted(statuses.items()))
    print(f"fuzz: {n_cases} cases in {elapsed:.1f} s (tmpfs full disk: {world.tmpfs is not None}): {summary}")
    n_failed = sum(map(len, failures.values()))
    assert not failures, f"{n_failed} of {n_cases} cases broke the contract, in {len(failures)} ways:\n\n" + (
        "\n\n".join(f"[{len(cases)} like this] {cases[0]}" for cases in failures.values())
    )


def test_fuzz_the_cli_and_the_config(world, capsys, monkeypatch):
    fuzz(N_CASES, world, capsys, monkeypatch)


@pytest.mark.slow
def test_fuzz_the_cli_and_the_config_long(world, capsys, monkeypatch):
    fuzz(N_SLOW_CASES, world, capsys, monkeypatch)


# ----------------------------------------------------------------------------------- the fuzz's own parts


def test_the_contract_accepts_one_error_line_and_argparse_usage():
    assert contract_problems(["eval"], 2, "", "spread eval: error: x: no such folder\n") == []
    usage = "usage: spread train [-h] --benchmark BENCHMARK\n     [--seed SEED]\nspread train: error: bad\n"
    assert contract_problems(["train"], 2, "", usage) == []
    assert contract_problems(["report"], 2, "", "warning: skipping x\nspread report: error: y\n") == []
    assert contract_problems(["x"], 2, "", "one\nspread x: error: two\n")
    assert contract_problems(["x"], 2, "", "spread x: error: a\nspread x: error: b\n")
    assert contract_problems(["x"], 1, "", "")
    assert contract_problems(["x"], 0, "", "Traceback (most recent call last):\n")


def test_the_full_disk_refuses_writes_and_mkdir(world):
    target = world.patched_disk / "x"
    with full_disk(world.patched_disk):
        for write in (lambda: target.mkdir(), lambda: target.write_text("x"), lambda: open(target, "w")):
            with pytest.raises(OSError) as err:
                write()
            assert err.value.errno == errno.ENOSPC
        assert (world.root / "a_file").read_text()  # reads, and paths elsewhere, as before
    if world.tmpfs is not None:
        with pytest.raises(OSError) as err:
            (world.tmpfs / "more").write_bytes(b"\0" * 8192)
        assert err.value.errno in (errno.ENOSPC, errno.EFBIG)


# ----------------------------------------------------------------------------------- what the fuzz found
# One test per traceback it found and that is fixed, named after its case.


def one_line(argv, capsys, monkeypatch) -> str:
    """Run ``argv``; assert it fails as a user's error, in one line, and return that line."""
    monkeypatch.delenv("SPREAD_DEBUG", raising=False)
    status, out, err, escaped = run_case(argv, capsys)
    assert escaped is None, escaped
    assert contract_problems(argv, status, out, err) == [] and status == 2, (status, err)
    return err.strip().splitlines()[-1]


def test_report_out_a_file_or_under_one(tmp_path, capsys, monkeypatch):
    (tmp_path / "runs").mkdir()
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "sub"):
        line = one_line(["report", str(tmp_path / "runs"), "--out", str(out)], capsys, monkeypatch)
        assert "is a file, not a folder" in line and "report" in line


def test_report_run_dir_name_too_long(tmp_path, capsys, monkeypatch):
    argv = ["report", str(tmp_path / ("n" * 300)), "--out", str(tmp_path / "r"), "--no-figures"]
    assert "File name too long" in one_line(argv, capsys, monkeypatch)


def test_eval_out_name_too_long(tmp_path, capsys, monkeypatch):
    from spread.files import NotAFolderError, check_folder

    with pytest.raises(NotAFolderError, match="cannot be a folder: File name too long"):
        check_folder(tmp_path / ("n" * 300) / "x")
    assert "File name too long" in one_line(["eval", str(tmp_path / ("n" * 300))], capsys, monkeypatch)


@pytest.mark.parametrize("benchmark", ["nope", ""])
def test_record_unknown_benchmark(benchmark, tmp_path, capsys, monkeypatch):
    argv = ["record", "--benchmark", benchmark, "--out", str(tmp_path / "d"), "--no-progress"]
    assert "unknown benchmark" in one_line(argv, capsys, monkeypatch)


@pytest.mark.parametrize(
    "option", [["--num-demos", "0"], ["--num-demos", "-5"], ["--image-size", "-8"], ["--workers", "-1"]]
)
def test_record_num_demos_image_size_or_workers_out_of_range(option, tmp_path, capsys, monkeypatch):
    argv = [
        "record",
        "--benchmark",
        "tabletop_object",
        "--out",
        str(tmp_path / "d"),
        "--no-progress",
        *option,
    ]
    assert "need num_demos >= 1" in one_line(argv, capsys, monkeypatch)
    assert not (tmp_path / "d").exists()  # refused before anything was written


@pytest.mark.parametrize("tasks", ["-1", "10", str(10**30)])
def test_record_tasks_out_of_range(tasks, tmp_path, capsys, monkeypatch):
    argv = ["record", "--benchmark", "tabletop_object", "--tasks", tasks, "--out", str(tmp_path / "d")]
    assert "has tasks 0..9; asked for" in one_line(argv, capsys, monkeypatch)


def test_record_out_under_proc(capsys, monkeypatch):
    if Path("/proc/spread-fuzz").exists() or not Path("/proc").is_dir():
        pytest.skip("needs a /proc that refuses new folders")
    argv = ["record", "--benchmark", "tabletop_object", "--tasks", "0", "--out", "/proc/spread-fuzz/out"]
    assert "cannot write /proc/spread-fuzz" in one_line(argv, capsys, monkeypatch)


def _eval_run(tmp_path: Path, results: bytes) -> Path:
    config, _results, policy = _valid_run(random.Random(0))
    run = tmp_path / "run"
    (run / "policies" / "stage_0").mkdir(parents=True)
    (run / "policies" / "stage_0" / "model.safetensors").write_bytes(b"")
    (run / "config.json").write_text(json.dumps(config))
    (run / "results.json").write_bytes(results)
    return run


@pytest.mark.parametrize(
    "results",
    [b"null", b"[]", b"[" * 100_000, b"\xff\xfe",
     b'{"task_order": [{}], "stages": [[0]], "success_matrix": []}',
     b'{"task_order": [0], "stages": 5, "success_matrix": []}',
     b'{"task_order": [0], "stages": [[3]], "success_matrix": []}'],
    ids=["null", "a-list", "nested-too-deep", "not-utf8", "task-a-dict", "stages-a-number",
         "stage-past-order"],
)  # fmt: skip
def test_eval_results_json_not_a_runs(results, tmp_path, capsys, monkeypatch):
    line = one_line(["eval", str(_eval_run(tmp_path, results))], capsys, monkeypatch)
    assert "results.json" in line


@pytest.mark.parametrize("device", ["tpu", "meta", "", "cuda:x"])
def test_eval_device_not_a_device(device, tmp_path, capsys, monkeypatch):
    line = one_line(["eval", str(tmp_path), "--device", device], capsys, monkeypatch)
    assert "argument --device" in line and "choose from auto, cpu, cuda, cuda:N" in line


@pytest.mark.parametrize(
    "change",
    [{"task_order": [{}, 1]}, {"task_order": [True, 1]}, {"task_order": ["0", 1]}, {"task_order": [-1, 1]},
     {"protocol": {"name": "sequential", "n_pretrain": "x"}}],
    ids=["task-a-dict", "task-a-bool", "task-a-string", "task-negative", "n_pretrain-a-string"],
)  # fmt: skip
def test_report_results_task_order_not_task_indices(change, tmp_path, capsys, monkeypatch):
    from spread.results import ResultsError, parse_results

    data = {**json.loads((GOLDEN / "smoke_er.json").read_text()), **change}
    with pytest.raises(ResultsError, match=r"task_order\[0\]|n_pretrain"):
        parse_results(data, tmp_path / "results.json")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "results.json").write_text(json.dumps(data))
    argv = ["report", str(tmp_path / "r"), "--out", str(tmp_path / "out"), "--no-figures"]
    assert "none of the 1 results files is valid" in one_line(argv, capsys, monkeypatch)


def test_report_results_nested_too_deep(tmp_path):
    from spread.results import ResultsError, read_results

    (tmp_path / "results.json").write_text("[" * 100_000)
    with pytest.raises(ResultsError, match="nested too deep"):
        read_results(tmp_path / "results.json")
