"""Issue 25's fault suite: what users do to a run, done to real `spread` subprocesses, and a table.

Every case runs the `smoke` preset of tabletop_object (seconds per run, deterministic on the CPU)
and then does what a user would do next, usually the same command again:

- SIGKILL at ``--kills`` seeded random points spread over demo recording, training steps,
  checkpoint writes, evaluation and `spread report`, each followed by the same command; at the end
  results.json (less "timings"), the demo files and the report equal an uninterrupted run's;
- two `spread train` on one --out; two runs sharing one demo cache;
- a truncated and a bit-flipped latest checkpoint, demo file and results.json;
- a full disk (OUT on a small tmpfs, or a small RLIMIT_FSIZE where mounting is not allowed): while
  writing checkpoints, while recording the demos, and under `spread eval` (filled between tasks);
- a read-only OUT (a read-only tmpfs remount as root, chmod otherwise);
- NaN actions in a demo file; NaN injected into a training batch's observations and actions;
- an edited config.json (its digest no longer matches): `spread eval` and the same `spread train`.

A case survives when nothing already written is lost (or the same command recovers it) and the
user sees one line saying what happened, with a fitting exit status. Every run is in a workspace
folder holding ``run/`` and ``demos/``, started there with the same relative command, so a copy of
a workspace is the same run. Each child is ``spread.cli.main`` with faulthandler on SIGUSR1: just
before each SIGKILL the suite asks for the child's Python stack, which names the phase it hit.

    python benchmarks/fault_suite.py                      # --seed 0 --kills 20, a temporary --out
    python benchmarks/fault_suite.py --kills 4 --cases kills,disk --out /tmp/faults
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import random
import re
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

BENCH, ALGO = "tabletop_object", "er"
N_TASKS, N_EPOCHS = 2, 2  # the smoke preset's stream, and the epochs DETERMINISTIC asks for
# as tests/test_faults.py: an uninterrupted run and a resumed one give the same results.json
DETERMINISTIC = [
    "train.deterministic=true", "device.device=cpu", "device.num_threads=1",
    f"train.n_epochs={N_EPOCHS}", "train.max_steps_per_epoch=4",
]  # fmt: skip
TRAIN = [
    "train", "--benchmark", BENCH, "--algo", ALGO, "--seed", "0", "--out", "run", "--preset", "smoke",
    "data.demo_dir=demos", *DETERMINISTIC,
]  # fmt: skip
SNAPSHOT_AT = N_EPOCHS + 1  # the checkpoint after stage 0: the run in progress most cases start from
CASES = ("kills", "concurrent", "checkpoint", "demo", "results", "disk", "readonly", "nan", "config")
PHASES = ("demo recording", "training step", "checkpoint write", "evaluation", "report")
# the cases known to fail, and why (docs/architecture.md, "Fault suite"); none since issue 38
KNOWN_OPEN: dict[str, str] = {}
EVAL = ["eval", "run", "--no-progress"]  # the reference run's last stage, on its own benchmark
LAUNCHER = """
import faulthandler, signal, sys
faulthandler.register(signal.SIGUSR1, all_threads=True)  # the stack, asked for just before a SIGKILL
{patch}
from spread.cli import main
sys.exit(main())
"""
NAN_BATCH = """
import spread.training.trainer as trainer
real_batch, real_epoch = trainer.to_policy_batch, trainer.Trainer.train_epoch

def nan_batch(batch, device):  # one NaN in {key} of every training batch
    batch = real_batch(batch, device)
    batch["{key}"] = batch["{key}"].clone()
    batch["{key}"][0, 0, 0] = float("nan")
    return batch

def train_epoch(self, *args, **kwargs):
    trainer.to_policy_batch = nan_batch
    try:
        return real_epoch(self, *args, **kwargs)
    finally:
        trainer.to_policy_batch = real_batch

trainer.Trainer.train_epoch = train_epoch
"""


@dataclass
class Row:
    case: str
    done: str
    survived: bool | None  # None: not testable here
    saw: str


@dataclass
class Done:
    code: int
    out: str
    err: str
    wall: float


class Suite:
    """The work folder, the children and the mounts, all undone by ``close``."""

    def __init__(self, root: Path, seed: int):
        self.root, self.rng = root, random.Random(seed)
        self.logs = root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self.env.setdefault("MUJOCO_GL", "egl")
        self.env.pop("SPREAD_DEBUG", None)  # what a user sees: one-line errors
        self.children: list[subprocess.Popen] = []
        self.mounts: list[Path] = []

    def start(self, ws: Path, args: list[str], patch: str = "", preexec=None) -> subprocess.Popen:
        log = self.logs / f"{len(self.children) + 1:03d}_{ws.name}_{args[0]}"
        cmd = [sys.executable, "-c", LAUNCHER.format(patch=patch), *args]
        files = open(f"{log}.out", "w"), open(f"{log}.err", "w")  # not pipes: a child never blocks on one
        proc = subprocess.Popen(
            cmd, cwd=ws, env=self.env, stdout=files[0], stderr=files[1], preexec_fn=preexec
        )
        proc.log, proc.files, proc.started = log, files, time.monotonic()
        self.children.append(proc)
        return proc

    def finish(self, proc: subprocess.Popen, timeout: float = 600) -> Done:
        code = proc.wait(timeout=timeout)
        for handle in proc.files:
            handle.close()
        text = (Path(f"{proc.log}.out").read_text(), Path(f"{proc.log}.err").read_text())
        return Done(code, *text, time.monotonic() - proc.started)

    def run(self, ws: Path, args: list[str], **kwargs) -> Done:
        return self.finish(self.start(ws, args, **kwargs))

    def kill(self, proc: subprocess.Popen) -> tuple[str | None, Done]:
        """SIGKILL ``proc`` just after its stack is dumped; the phase the stack names (None: it had ended)."""
        if proc.poll() is not None:
            return None, self.finish(proc)
        err = Path(f"{proc.log}.err")
        os.kill(proc.pid, signal.SIGUSR1)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and proc.poll() is None:  # the main thread's last frame: ours
            if 'File "<string>"' in err.read_text(errors="replace"):
                break
            time.sleep(0.001)
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
        done = self.finish(proc)
        return phase_of(done.err), done

    def mount(self, folder: Path, options: str) -> bool:
        mounted = mount_tmpfs(folder, options)
        if mounted:
            self.mounts.append(folder)
        return mounted

    def close(self) -> None:
        for proc in self.children:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for handle in proc.files:
                handle.close()
        for folder in reversed(self.mounts):
            subprocess.run(["umount", str(folder)], capture_output=True)

    def workspace(self, name: str, source: Path | None = None) -> Path:
        """A fresh workspace, or a copy of ``source`` (the lock file stays behind, as a copy would)."""
        ws = self.root / name
        if source is None:
            ws.mkdir(parents=True, exist_ok=True)  # it may be a mount point
        else:
            shutil.copytree(source, ws, ignore=shutil.ignore_patterns(".lock"), dirs_exist_ok=True)
        return ws

    def show(self, text: str) -> str:
        """A line as the table shows it: the work folder as OUT, at most 220 characters."""
        text = text.replace(str(self.root), "OUT")
        return text if len(text) <= 220 else text[:217] + "..."


def mount_tmpfs(folder: Path, options: str) -> bool:
    """A tmpfs at ``folder``; False where mounting is not allowed (not root, no CAP_SYS_ADMIN)."""
    folder.mkdir(parents=True, exist_ok=True)
    command = ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)]
    return subprocess.run(command, capture_output=True).returncode == 0


@contextlib.contextmanager
def small_tmpfs(folder: Path, size_kb: int):
    """A ``size_kb`` KiB tmpfs at ``folder`` while the block runs; yields False where mounting is not
    allowed (then nothing is mounted)."""
    mounted = mount_tmpfs(folder, f"size={size_kb}k")
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def fill_disk(folder: Path) -> Path:
    """Take every free block of the file system ``folder`` is on, in the file ``folder/filler``."""
    filler = folder / "filler"
    with contextlib.suppress(OSError), open(filler, "ab", buffering=0) as handle:
        while True:
            handle.write(b"\0" * 4096)
    return filler


def resize(folder: Path, size: str) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size}", str(folder)], check=True)


def report_args(out: str) -> list[str]:
    return ["report", "run", "--out", out]


# ----------------------------------------------------------------------------------- what a child said


def phase_of(stderr: str) -> str:
    """The phase a faulthandler dump names: the first rule with a frame on the main thread's stack."""
    dump = stderr[stderr.find("most recent call first") :]
    threads = re.split(r"\n(?=(?:Current thread|Thread) 0x)", dump)
    main = next((t for t in threads if "spread/cli.py" in t), "")
    frames = re.findall(r'File "([^"]+)", line \d+ in (\S+)', main)
    rules = [
        ("report", lambda f, fn: "spread/report/" in f),
        ("demo recording", lambda f, fn: f.endswith("spread/data/demos.py")),
        ("checkpoint write", lambda f, fn: f.endswith("checkpoint.py") and fn == "save"),
        ("results/policy write", lambda f, fn: fn in ("write_results", "save_policy")),
        ("resume (checkpoint load)", lambda f, fn: fn == "load_latest"),
        ("evaluation", lambda f, fn: fn in ("evaluate_task", "_selection_eval")),
        ("training step", lambda f, fn: fn in ("train_epoch", "_zero_shot_pass")),
    ]
    for phase, match in rules:
        if any(match(f, fn) for f, fn in frames):
            return phase
    return (
        "startup" if frames else "exiting (no Python stack left)"
    )  # imports, the text encoder, loading demos


def said(text: str) -> list[str]:
    """What the user reads: the lines less progress bars and the suite's own stack dump."""
    dump = re.search(r"^(Current thread|Thread) 0x", text, re.M)
    lines = [line.split("\r")[-1].strip() for line in text[: dump.start() if dump else None].splitlines()]
    return [line for line in lines if line and not line.startswith("Loading weights")]


def one_line(done: Done, start: str = "spread ") -> str | None:
    """The single stderr line starting with ``start``; None if there is not exactly one, or a traceback."""
    lines = [line for line in said(done.err) if line.startswith(start)]
    return lines[0] if len(lines) == 1 and "Traceback" not in done.err else None


def seen(done: Done, line: str | None) -> str:
    return line or f"exit {done.code}: {' / '.join(said(done.err))}"


# ----------------------------------------------------------------------------------- files


def comparable(results: dict) -> dict:
    # the content digest covers the timings too
    return {k: v for k, v in results.items() if k not in ("timings", "content_sha256")}


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def pointer(run: Path) -> int:
    data = read_json(run / "checkpoints" / "latest.json")
    return data["number"] if isinstance(data, dict) and isinstance(data.get("number"), int) else -1


def tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (less lock files), to tell what a fault changed."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.name.endswith(".lock")
    }


def report_tree(folder: Path) -> dict[str, str]:
    """``tree`` of a report, a PDF only checked for being one (matplotlib stamps its creation time)."""
    digests = tree(folder)
    for name in digests:
        if name.endswith(".pdf"):
            digests[name] = str((folder / name).read_bytes()[:5] == b"%PDF-")
    return digests


def changed(before: dict[str, str], folder: Path) -> list[str]:
    after = tree(folder)
    return [name for name, digest in before.items() if after.get(name) != digest]


def unkept(before: dict[str, str], run: Path) -> list[str]:
    """The run's files a fault changed, less a results.json that moved ahead and still reads."""
    from spread.results import ResultsError, read_results

    lost = changed(before, run)
    if "results.json" in lost:  # an evaluation after the last checkpoint writes it (docs/training.md)
        with contextlib.suppress(ResultsError):
            read_results(run / "results.json")
            lost.remove("results.json")
    return lost


def truncate(path: Path) -> str:
    size = path.stat().st_size
    path.write_bytes(path.read_bytes()[: size // 2])
    return f"cut to {size // 2} of {size} bytes"


def flip_bit(
    path: Path, rng: random.Random, spans: list[tuple[int, int]] | None = None, bit: int | None = None
):
    """Flip a random bit of the file, or of its bytes in ``spans`` ((start, size) pairs): its place."""
    data = bytearray(path.read_bytes())
    if spans:
        start, size = rng.choice(spans)
        offset = start + rng.randrange(size)
    else:
        offset = rng.randrange(len(data))
    bit = rng.randrange(8) if bit is None else bit
    data[offset] ^= 1 << bit
    path.write_bytes(bytes(data))
    return offset, bit


def safetensors_data_start(path: Path) -> int:
    """Where a safetensors file's tensor data begins: after its 8-byte length and its JSON header."""
    return 8 + int.from_bytes(path.read_bytes()[:8], "little")


def safetensors_region(path: Path, offset: int) -> str:
    return "its JSON header" if offset < safetensors_data_start(path) else "its tensor data"


def hdf5_spans(path: Path) -> list[tuple[str, int, int]]:
    """``(dataset, start, size)`` of every stored block (a chunk, or a contiguous array) of the file."""
    import h5py

    spans = []
    with h5py.File(path, "r") as handle:
        for key in datasets(handle):
            ds = handle[key].id
            if handle[key].chunks is None:
                blocks = [(ds.get_offset(), ds.get_storage_size())]
            else:
                blocks = [(c.byte_offset, c.size) for c in map(ds.get_chunk_info, range(ds.get_num_chunks()))]
            spans += [(key, start, size) for start, size in blocks if start is not None and size]
    return spans


def hdf5_region(path: Path, offset: int) -> str:
    """The dataset whose stored bytes hold ``offset``, else HDF5 metadata (or free space)."""
    found = [key for key, start, size in hdf5_spans(path) if start <= offset < start + size]
    return f"the data of {found[0]}" if found else "HDF5 metadata or free space"


def datasets(handle) -> list[str]:
    import h5py

    found = []
    handle.visititems(lambda key, obj: found.append(key) if isinstance(obj, h5py.Dataset) else None)
    return found


def same_demos(a: Path, b: Path) -> bool:
    """Every demo array of each file in ``a`` equals ``b``'s (the files' bytes may differ)."""
    import h5py
    import numpy as np

    files = sorted(p.name for p in a.glob("*.hdf5"))
    if files != sorted(p.name for p in b.glob("*.hdf5")):
        return False
    try:
        for name in files:
            with h5py.File(a / name, "r") as x, h5py.File(b / name, "r") as y:
                keys = datasets(x)
                if keys != datasets(y) or not all(np.array_equal(x[k][()], y[k][()]) for k in keys):
                    return False
    except OSError:  # unreadable (a checksum that fails)
        return False
    return True


def latest_loads(run: Path) -> str | None:
    """None when the newest checkpoint loads with no fallback and holds finite weights, else why not."""
    import torch

    from spread.training.checkpoint import CheckpointError, CheckpointStore

    if pointer(run) < 0:
        return None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            policy, _ = CheckpointStore(run / "checkpoints").load_latest()
        except CheckpointError as exc:
            return str(exc)
    if caught:
        return str(caught[0].message)
    if not all(torch.isfinite(v).all() for v in policy.values() if v.is_floating_point()):
        return "non-finite weights in the latest checkpoint"
    return None


def demos_valid(demos: Path) -> str | None:
    from spread.data.hdf5 import DemoFileError, inspect_demo_file

    for path in sorted(demos.glob("*.hdf5")):
        try:
            inspect_demo_file(path)
        except DemoFileError as exc:
            return str(exc)
    return None


# ----------------------------------------------------------------------------------- the reference


@dataclass
class Reference:
    ws: Path  # the uninterrupted run, complete
    snapshot: Path  # a copy of it right after checkpoint SNAPSHOT_AT
    results: dict
    gaps: dict[int, float]  # seconds from checkpoint n to checkpoint n + 1
    demo_s: float  # from the first .partial to the last finished demo file
    ckpt_bytes: int
    report: Path | None = None
    report_s: float = 0.0

    @property
    def demos(self) -> Path:
        return self.ws / "demos"

    def same(self, ws: Path, demos: bool = True) -> bool:
        """``ws``'s results.json (less timings), and its demo files, equal this run's."""
        results = read_json(ws / "run" / "results.json")
        equal = isinstance(results, dict) and comparable(results) == comparable(self.results)
        return equal and (not demos or same_demos(ws / "demos", self.demos))


def reference(suite: Suite) -> Reference:
    """An uninterrupted run, timed checkpoint by checkpoint; stopped once (SIGSTOP) to copy it."""
    ws = suite.workspace("reference")
    run, demos = ws / "run", ws / "demos"
    proc = suite.start(ws, TRAIN)
    times: dict[int, float] = {}
    demo_first = demo_last = snapshot = None
    paused = 0.0
    while proc.poll() is None:
        now, number = time.monotonic(), pointer(run)
        if number >= 0 and number not in times:
            times[number] = now - paused
            if number == SNAPSHOT_AT:
                os.kill(proc.pid, signal.SIGSTOP)  # a consistent copy of a run in progress
                snapshot = suite.workspace("snapshot", ws)
                os.kill(proc.pid, signal.SIGCONT)
                paused += time.monotonic() - now
        if demo_last is None and demos.is_dir():
            if demo_first is None and any(demos.glob("*.partial")):
                demo_first = now
            if len(list(demos.glob("*.hdf5"))) == N_TASKS:
                demo_last = now
        time.sleep(0.002)
    done = suite.finish(proc)
    if done.code != 0 or snapshot is None:
        raise RuntimeError(f"the reference run failed:\n{done.err[-3000:]}")
    numbers = sorted(times)
    ckpt = run / "checkpoints" / f"ckpt_{numbers[-1]:06d}"
    return Reference(
        ws=ws,
        snapshot=snapshot,
        results=json.loads((run / "results.json").read_text()),
        gaps={n: times[m] - times[n] for n, m in zip(numbers, numbers[1:])},
        demo_s=(demo_last or 0) - (demo_first or 0),
        ckpt_bytes=sum(p.stat().st_size for p in ckpt.iterdir()),
    )


def reference_report(suite: Suite, ref: Reference) -> Path:
    """`spread report` of the reference run, uninterrupted (made once, timed)."""
    if ref.report is None:
        done = suite.run(ref.ws, report_args("report_reference"))
        if done.code != 0:
            raise RuntimeError(f"the reference report failed:\n{done.err[-3000:]}")
        ref.report, ref.report_s = ref.ws / "report_reference", done.wall
    return ref.report


def resumed_row(suite: Suite, ref: Reference, case: str, what: str, ws: Path) -> Row:
    """The same command on a damaged run: one warning line, exit 0, the reference's results and demos."""
    done = suite.run(ws, TRAIN)
    line, same = one_line(done, "warning:"), ref.same(ws)
    saw = (
        seen(done, line)
        if done.code or line
        else "no warning" + ("" if same else "; results unlike the reference's")
    )
    return Row(
        case, what + "; the same command", done.code == 0 and line is not None and same, suite.show(saw)
    )


def refused_row(suite: Suite, case: str, what: str, ws: Path, want: str, **kwargs) -> tuple[Row, Done]:
    """The same command on a damaged run: one error line holding ``want``, exit 2, the run as it was."""
    before = tree(ws / "run")
    done = suite.run(ws, TRAIN, **kwargs)
    line = one_line(done)
    lost = unkept(before, ws / "run")
    ok = done.code == 2 and line is not None and want.lower() in line.lower() and not lost
    saw = seen(done, line) + (f"; changed {lost}" if lost else "")
    return Row(case, what + "; the same command", ok, suite.show(saw)), done


# ----------------------------------------------------------------------------------- SIGKILL anywhere


@dataclass
class Aim:
    phase: str
    gap: int = -1  # the checkpoint after which to kill (-1: demo recording, report)
    fraction: float = 0.0  # how far into the reference's time to the next checkpoint (1: its write)


@dataclass
class Kill:
    aim: Aim
    before: int  # the checkpoint the attempt started from
    gap: int = -1  # the gap it was timed in
    phase: str | None = None  # what the stack said; None: the attempt finished before the kill
    at: float = 0.0  # seconds into the attempt
    found: list[str] = field(default_factory=list)  # what was wrong on disk after it
    done: Done | None = None


def plan_kills(rng: random.Random, n_kills: int) -> list[Aim]:
    """Round-robin over the phases; the training run's kills sorted along it, so each one lies ahead."""
    stages = [s * (N_EPOCHS + 2) for s in range(N_TASKS)]
    epochs = [base + e for base in stages for e in range(N_EPOCHS)]  # then train, then evaluate
    ends = [base + N_EPOCHS for base in stages]  # then the stage's evaluation of every task seen
    aims = []
    for i in range(n_kills):
        phase = PHASES[i % len(PHASES)]
        if phase == "training step":
            aims.append(Aim(phase, rng.choice(epochs), rng.uniform(0.05, 0.35)))
        elif phase == "evaluation":
            gap = rng.choice(epochs + ends)
            aims.append(Aim(phase, gap, rng.uniform(*((0.05, 0.6) if gap in ends else (0.5, 0.85)))))
        elif phase == "checkpoint write":
            # not the run's last two checkpoints: the process ends a moment after them, so a kill
            # aimed there finds the run finished (checkpoint writes take milliseconds here)
            aims.append(Aim(phase, rng.randrange(N_TASKS * (N_EPOCHS + 2) - 2), 1.0))
        else:
            aims.append(Aim(phase, -1, rng.random()))
    ahead = sorted((a for a in aims if a.gap >= 0), key=lambda a: (a.gap, a.fraction))
    return [a for a in aims if a.phase == "demo recording"] + ahead + [a for a in aims if a.phase == "report"]


@dataclass
class Startup:
    """Seconds from the text encoder's "Loading weights: 100%" to the resumed work, learnt per attempt."""

    samples: list[float] = field(default_factory=list)

    def estimate(self) -> float:
        return statistics.median(self.samples) if self.samples else 1.0


LOADED = "Loading weights: 100%"  # the text encoder is in: the rest of the startup is short


def trigger(proc, aim: Aim, ws: Path, ref: Reference, rng: random.Random, startup: Startup):
    """Wait for the moment ``aim`` names: ``(seconds still to wait, the gap it lands in)``, or None.

    A kill aimed at a gap the run has passed lands in the gap it resumes into, timed from the end
    of its startup, so that kills need not move the run on; None: the run ended first.
    """
    run, demos, err = ws / "run", ws / "demos", Path(f"{proc.log}.err")
    start_ns, at_start = time.time_ns(), pointer(run)
    loaded = moved = None
    while proc.poll() is None:
        now, number = time.monotonic(), pointer(run)
        if loaded is None and LOADED in err.read_text(errors="replace"):
            loaded = now
        if moved is None and number != at_start:
            moved = now
            if loaded is not None and at_start in ref.gaps and number == at_start + 1:
                startup.samples.append(moved - loaded - ref.gaps[at_start])
        if aim.phase == "demo recording":
            if any(mtime(p) >= start_ns for p in demos.glob("*.partial")):
                return rng.uniform(0, ref.demo_s / 2), -1
        elif aim.fraction >= 1.0:  # a checkpoint folder this attempt has begun and not finished
            after = max(number, aim.gap)
            folders = (run / "checkpoints").glob("ckpt_*")
            if any(int(p.name[5:]) > after and mtime(p) >= start_ns for p in folders):
                return rng.uniform(0, 0.02), after
        elif aim.gap > at_start:
            if number >= aim.gap:
                return aim.fraction * ref.gaps.get(number, 0.5), number
        elif loaded is not None:
            return startup.estimate() - (now - loaded) + aim.fraction * ref.gaps.get(at_start, 0.5), at_start
        time.sleep(0.002)
    return None


def resumed_from(number: int) -> str:
    return f"resumed from checkpoint {number}" if number >= 0 else "no checkpoint yet"


def mtime(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except FileNotFoundError:
        return -1


def case_kills(suite: Suite, ref: Reference, n_kills: int) -> list[Row]:
    ws = suite.workspace("killed")
    run, demos = ws / "run", ws / "demos"
    aims, kills, startup = plan_kills(suite.rng, n_kills), [], Startup()
    for aim in [a for a in aims if a.phase != "report"]:
        if aim.phase == "demo recording" and len(list(demos.glob("*.hdf5"))) == N_TASKS:
            aim = Aim("training step", max(pointer(run), 0), suite.rng.uniform(0.05, 0.35))  # all recorded
        kill = Kill(aim, pointer(run))
        proc = suite.start(ws, TRAIN)
        when = trigger(proc, aim, ws, ref, suite.rng, startup)
        if when is not None:
            time.sleep(max(0.0, when[0]))
            kill.at, kill.gap = time.monotonic() - proc.started, when[1]
        kill.phase, kill.done = suite.kill(proc)
        kills.append(kill)
        if kill.phase is None:
            break  # the run is complete: nothing more to kill in it
        kill.found = [x for x in (latest_loads(run), demos_valid(demos)) if x]
        if pointer(run) < kill.before:
            kill.found.append(f"the checkpoint went back from {kill.before} to {pointer(run)}")
    final = suite.run(ws, TRAIN)
    rows = []
    for kill, rerun in zip(kills, [k.done for k in kills[1:]] + [final]):
        aim = kill.aim
        if kill.phase is None:
            rows.append(Row("SIGKILL", f"aimed at {aim.phase}: the run finished first", None, ""))
            continue
        where = (
            f"{aim.fraction:.0%} into checkpoint {kill.gap}'s gap" if kill.gap >= 0 else "recording the demos"
        )
        where = f"writing checkpoint {kill.gap + 1}" if aim.fraction >= 1 else where
        notes = [line for line in said(rerun.err) if line.startswith(("warning:", "spread "))]
        errors = "Traceback" in rerun.err or any(line.startswith("spread ") for line in notes)
        rows.append(
            Row(
                f"SIGKILL {len(rows) + 1} of {n_kills}",
                f"`spread train` aimed at {aim.phase} ({where}); hit **{kill.phase}** {kill.at:.1f} s "
                f"into the attempt ({resumed_from(kill.before)}); the same command",
                not kill.found and not errors and rerun.code in (0, -signal.SIGKILL),
                suite.show("; ".join(kill.found + notes[:1]) or "nothing: the rerun resumed silently"),
            )
        )
    problems = [x for x in (latest_loads(run), demos_valid(demos)) if x]
    equal = final.code == 0 and ref.same(ws)
    report_aims = [a for a in aims if a.phase == "report"]
    rows += case_report_kills(suite, ref, report_aims, n_kills, len(rows)) if report_aims else []
    hits: dict[str, int] = {}
    for row in rows:
        hit = re.search(r"hit \*\*(.+?)\*\*", row.done)
        if hit:
            hits[hit.group(1)] = hits.get(hit.group(1), 0) + 1
    summary = (said(final.out) or ["(no output)"])[-1]
    if equal:
        summary += "; results.json (less timings) and the demo files equal the uninterrupted run's"
    rows.append(
        Row(
            "SIGKILL: the killed run at the end",
            f"{sum(hits.values())} kills ({', '.join(f'{n} {p}' for p, n in sorted(hits.items()))}, "
            "by the stack), each followed by the same command",
            equal and not problems,
            suite.show("; ".join([summary, *problems])),
        )
    )
    return rows


def case_report_kills(suite: Suite, ref: Reference, aims: list[Aim], n_kills: int, offset: int) -> list[Row]:
    expected = reference_report(suite, ref)
    rows, reruns = [], []
    for i, aim in enumerate(aims, offset + 1):
        proc = suite.start(ref.ws, report_args("report_killed"))
        time.sleep(0.1 + aim.fraction * ref.report_s)
        at = time.monotonic() - proc.started
        phase, done = suite.kill(proc)
        reruns.append(done)
        hit = f"hit **{phase}** {at:.1f} s in" if phase else "it had finished before the kill"
        rows.append(Row(f"SIGKILL {i} of {n_kills}", f"`spread report`; {hit}; the same command", None, ""))
    final = suite.run(ref.ws, report_args("report_killed"))
    same = final.code == 0 and report_tree(ref.ws / "report_killed") == report_tree(expected)
    for row, rerun in zip(rows, reruns[1:] + [final]):
        row.survived = same and "Traceback" not in rerun.err and rerun.code in (0, -signal.SIGKILL)
        row.saw = "nothing: the rerun wrote the report again"
    rows[-1].saw = suite.show(said(final.out)[-1] if final.code == 0 else f"exit {final.code}")
    rows[-1].saw += "; the report equals the uninterrupted one, file for file" if same else "; it differs"
    return rows


# ----------------------------------------------------------------------------------- the other cases


def case_concurrent(suite: Suite, ref: Reference) -> list[Row]:
    """Two terminals: two runs on one fresh demo cache at once, and a third on the first one's OUT."""
    ws = suite.workspace("concurrent")
    more = ["data.n_demos=4"]  # recording takes seconds: the two runs' startups overlap within it
    first, sharing = suite.start(ws, [*TRAIN, *more]), suite.start(ws, [*with_out(TRAIN, "other"), *more])
    deadline = time.monotonic() + 120
    while (read_json(ws / "run" / ".lock") or {}).get("pid") != first.pid and time.monotonic() < deadline:
        time.sleep(0.01)
    second = suite.run(ws, [*TRAIN, *more])
    first_running = first.poll() is None
    first_done, sharing_done = suite.finish(first), suite.finish(sharing)
    results = [read_json(ws / out / "results.json") or {} for out in ("run", "other")]
    both = (
        first_done.code == sharing_done.code == 0 and results[0].get("status") == "complete"
        and comparable(results[0]) == comparable(results[1]) and demos_valid(ws / "demos") is None
    )  # fmt: skip
    line = one_line(second)
    held = second.code == 2 and line is not None and f"pid {first.pid}" in line and first_running and both
    waits = [line for done in (first_done, sharing_done) for line in said(done.err) if "waiting" in line]
    return [
        Row(
            "two `spread train` on one --out",
            f"a second run on a training run's OUT: exit {second.code} after {second.wall:.1f} s "
            "(its startup); the first one finished",
            held,
            suite.show(seen(second, line)),
        ),
        Row(
            "two runs sharing one demo cache",
            "two runs on one fresh demo cache, started together (4 demos a task): both finished, with "
            "the same results",
            both if waits else None,  # without an overlap nothing was tested
            suite.show(waits[0] if waits else "no overlap this time: the second found the files finished"),
        ),
    ]


def with_out(args: list[str], out: str) -> list[str]:
    at = args.index("--out") + 1
    return [*args[:at], out, *args[at + 1 :]]


def case_checkpoint(suite: Suite, ref: Reference) -> list[Row]:
    ws = suite.workspace("checkpoint_truncated", ref.snapshot)
    folder = ws / "run" / "checkpoints" / f"ckpt_{SNAPSHOT_AT:06d}"
    what = f"latest training_state.safetensors {truncate(folder / 'training_state.safetensors')}"
    rows = [resumed_row(suite, ref, "truncated latest checkpoint", what, ws)]
    ws = suite.workspace("checkpoint_flipped", ref.snapshot)
    path = ws / "run" / "checkpoints" / f"ckpt_{SNAPSHOT_AT:06d}" / "model.safetensors"
    offset, bit = flip_bit(path, suite.rng)
    what = f"bit {bit} of byte {offset} of the latest model.safetensors ({safetensors_region(path, offset)})"
    rows.append(resumed_row(suite, ref, "bit-flipped latest checkpoint", what, ws))
    return rows


def first_demo(ws: Path) -> Path:
    return sorted((ws / "demos").glob("*.hdf5"))[0]


def case_demo(suite: Suite, ref: Reference) -> list[Row]:
    ws = suite.workspace("demo_truncated", ref.snapshot)
    rows = [resumed_row(suite, ref, "truncated demo file", f"a demo file {truncate(first_demo(ws))}", ws)]
    for where in ("anywhere", "arrays"):
        ws = suite.workspace(f"demo_flipped_{where}", ref.snapshot)
        path = first_demo(ws)
        spans = [(start, size) for _, start, size in hdf5_spans(path)] if where == "arrays" else None
        offset, bit = flip_bit(path, suite.rng, spans)
        case = "bit-flipped demo file" + (" (in its stored arrays)" if spans else "")
        what = f"bit {bit} of byte {offset} of a demo file ({hdf5_region(path, offset)})"
        before = tree(ws / "run")
        done = suite.run(ws, TRAIN)
        if done.code == 0:  # the flip missed every byte training reads (e.g. the unread `states`)
            saw = "nothing: the run does not read that byte; " + (said(done.out) or [""])[-1]
            rows.append(Row(case, what + "; the same command", ref.same(ws, demos=False), suite.show(saw)))
            continue
        line, lost = one_line(done), unkept(before, ws / "run")
        path.unlink()  # what the line says to do
        again = suite.run(ws, TRAIN)
        ok = done.code == 2 and line is not None and not lost and again.code == 0 and ref.same(ws)
        what += "; the same command, then the file deleted as the line says and the same command"
        rows.append(Row(case, what, ok, suite.show(seen(done, line))))
    return rows


def case_results(suite: Suite, ref: Reference) -> list[Row]:
    from spread.training.checkpoint import CheckpointStore

    rows = []
    for name, damage in (("truncated", truncate), ("bit-flipped", flip_bit)):
        ws = suite.workspace(f"results_{damage.__name__}", ref.ws)
        path = ws / "run" / "results.json"
        if damage is truncate:
            what = f"results.json {truncate(path)}"
        else:
            offset, bit = flip_bit(path, suite.rng)
            around = path.read_bytes()[max(0, offset - 6) : offset + 6]
            what = f"bit {bit} of byte {offset} of results.json (now {around!r})"
        done = suite.run(ws, report_args("report"))
        _, state = CheckpointStore(ws / "run" / "checkpoints").load_latest()
        kept = comparable(state["results"]) == comparable(ref.results)  # what the train command holds
        if done.code == 0:  # still valid: the report must be the reference's
            expected = read_json(reference_report(suite, ref) / "summary.json")
            same = read_json(ws / "report" / "summary.json") == expected
            saw = "nothing: the report " + ("is the reference's" if same else "shows a changed number")
            rows.append(Row(f"{name} results.json", what + "; `spread report`", same and kept, saw))
            continue
        line = one_line(done)
        what += "; `spread report` (the last checkpoint still holds the results)"
        rows.append(
            Row(
                f"{name} results.json",
                what,
                done.code == 2 and line is not None and kept,
                suite.show(seen(done, line)),
            )
        )
    return rows + [results_flip_census(ref)]


def results_flip_census(ref: Reference) -> Row:
    """Every single-bit flip of results.json, read as the report reads it (in this process)."""
    from spread.integrity import digest_matches
    from spread.results import ResultsError, parse_results

    raw = (ref.ws / "run" / "results.json").read_bytes()

    def view(data):
        if digest_matches(data) is False:  # read_results's check, without a file per flip
            raise ResultsError("results.json", "content_sha256", "changed")
        run = parse_results(data, "results.json")
        return [
            getattr(run, k)
            for k in ("status", "algo", "config", "tasks", "success_matrix", "curves", "metrics")
        ]

    expected, counts = view(json.loads(raw)), {"refused": 0, "harmless": 0, "silent": 0}
    for offset in range(len(raw)):
        for bit in range(8):
            flipped = bytearray(raw)
            flipped[offset] ^= 1 << bit
            try:
                got = view(json.loads(bytes(flipped).decode()))
            except (
                ResultsError,
                ValueError,
            ):  # a UnicodeDecodeError is a ValueError, as `spread report` reads it
                counts["refused"] += 1
                continue
            counts["harmless" if got == expected else "silent"] += 1
    total = sum(counts.values())
    share = {k: f"{100 * v / total:.1f} %" for k, v in counts.items()}
    return Row(
        "results.json, every single-bit flip",
        f"all {total} single-bit flips of the reference's results.json, read as `spread report` reads it",
        counts["silent"] == 0,
        f"{share['refused']} refused in one line, {share['harmless']} change nothing the report reads, "
        f"{share['silent']} change a number or a name silently",
    )


def case_disk(suite: Suite, ref: Reference) -> list[Row]:
    """The run goes on from the snapshot until its disk is full; then, with room, the same command."""
    folder, preexec = suite.root / "full_disk", None
    used = sum(-(-p.stat().st_size // 4096) * 4096 for p in ref.snapshot.rglob("*") if p.is_file())
    size_kb = (used + ref.ckpt_bytes // 2) // 1024  # room for half the next checkpoint (tmpfs: pages)
    if suite.mount(folder, f"size={size_kb}k"):
        how = f"OUT (run and demo cache) on a {size_kb} KiB tmpfs"
    else:
        limit = ref.ckpt_bytes // 4  # about half the largest checkpoint file

        def preexec():  # writes past the limit fail with EFBIG instead of killing the process
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        how = f"no mount allowed: RLIMIT_FSIZE of {limit} bytes (EFBIG for ENOSPC)"
    ws = suite.workspace(folder.name, ref.snapshot)
    row, _ = refused_row(suite, "full disk", how, ws, "cannot write", preexec=preexec)
    problems = [x for x in (latest_loads(ws / "run"),) if x] + [p.name for p in ws.rglob(".*.tmp*")]
    if folder in suite.mounts:
        subprocess.run(["mount", "-o", "remount,size=64m", str(folder)], check=True)  # make room
    again = suite.run(ws, TRAIN)
    row.survived = row.survived and not problems and again.code == 0 and ref.same(ws)
    row.done += ", then with room the same command: it finished as the reference"
    row.saw = suite.show("; ".join([row.saw, *problems]))
    return [row, case_disk_recording(suite, ref), case_disk_eval(suite, ref)]


def partial_demos(demos: Path) -> dict[str, int]:
    """The complete demos (those with ``num_samples``) of each partial file; -1: it does not open."""
    import h5py

    counts = {}
    for path in sorted(demos.glob("*.partial")):
        try:
            with h5py.File(path, "r") as handle:
                counts[path.name] = sum("num_samples" in g.attrs for g in handle["data"].values())
        except (OSError, KeyError):
            counts[path.name] = -1
    return counts


def case_disk_recording(suite: Suite, ref: Reference) -> Row:
    """A fresh run whose disk fills while it records its demos; then, with room, the same command."""
    folder, preexec = suite.root / "full_disk_recording", None
    demo_bytes = sum(p.stat().st_size for p in ref.demos.glob("*.hdf5"))
    size_kb = int(demo_bytes * 1.1) // 1024 + 16  # the demos and config.json, less the room a demo asks
    if suite.mount(folder, f"size={size_kb}k"):
        how = f"a fresh OUT (run and an empty demo cache) on a {size_kb} KiB tmpfs"
    else:
        limit = demo_bytes // (2 * N_TASKS)  # half a demo file

        def preexec():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        how = f"no mount allowed: RLIMIT_FSIZE of {limit} bytes (EFBIG for ENOSPC)"
    ws = suite.workspace(folder.name)
    done = suite.run(ws, TRAIN, preexec=preexec)
    line = one_line(done)
    said_full = (
        line is not None and ("disk is full" in line or "File too large" in line) and ".partial" in line
    )
    kept, finished = partial_demos(ws / "demos"), len(list((ws / "demos").glob("*.hdf5")))
    problems = [x for x in (demos_valid(ws / "demos"),) if x] + [
        f"{n} does not open" for n, k in kept.items() if k < 0
    ]
    if folder in suite.mounts:
        resize(folder, "64m")
    again = suite.run(ws, TRAIN)
    ok = done.code == 2 and said_full and not problems and again.code == 0 and ref.same(ws)
    what = (
        f"{how}: `spread train` records the demos first ({finished} file(s) finished and a partial one "
        f"holding {', '.join(map(str, kept.values())) or 'no'} demo(s) kept); then with room the same "
        "command: it finished as the reference"
    )
    return Row("full disk while recording", what, ok, suite.show("; ".join([seen(done, line), *problems])))


def case_disk_eval(suite: Suite, ref: Reference) -> Row:
    """`spread eval` of the complete run into an OUT whose disk fills after its first task."""
    folder = suite.root / "full_disk_eval"
    if not suite.mount(folder, "size=1m"):
        return Row("`spread eval` on a full disk", "no mount allowed", None, "not testable without a tmpfs")
    ws = suite.workspace("eval_disk", ref.ws)
    out, before = folder / "eval", tree(ws / "run")
    args = [*EVAL, "--out", str(out)]
    proc = suite.start(ws, args)
    while proc.poll() is None and not (out / "eval.json").exists():  # its first task is written
        time.sleep(0.005)
    filler = fill_disk(folder)
    done = suite.finish(proc)
    if done.code == 0:
        return Row("`spread eval` on a full disk", "the disk filled after the evaluation ended", None, "")
    line, kept = one_line(done), read_json(out / "eval.json") or {}
    filler.unlink()
    again = suite.run(ws, args)
    final = read_json(out / "eval.json") or {}
    ok = (
        done.code == 2 and line is not None and "disk is full" in line and "eval.json" in line
        and len(kept.get("tasks", [])) >= 1 and not changed(before, ws / "run")
        and again.code == 0 and final.get("status") == "complete"
        and final.get("tasks_resumed") == len(kept["tasks"])
    )  # fmt: skip
    what = (
        f"OUT on a 1 MiB tmpfs, filled once the first task's eval.json was written; then with room the same "
        f"command: it resumed after the {len(kept.get('tasks', []))} kept task(s) and finished"
    )
    return Row("`spread eval` on a full disk", what, ok, suite.show(seen(done, line)))


@contextlib.contextmanager
def read_only_copy(source: Path, folder: Path):
    """``source`` copied to ``folder``, made read-only; yields how, or None where nothing stops root."""
    mounted = mount_tmpfs(folder, "size=64m")
    shutil.copytree(source, folder, ignore=shutil.ignore_patterns(".lock"), dirs_exist_ok=True)
    paths = [folder, *folder.rglob("*")]
    if mounted:
        subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True)
        how = "OUT on a tmpfs remounted read-only"
    else:
        for path in paths:
            path.chmod(path.stat().st_mode & ~0o222)
        how = "OUT and its files chmod a-w"
    try:
        with contextlib.suppress(OSError):
            (folder / ".probe").touch()
        yield None if (folder / ".probe").exists() else how  # root writes through chmod
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], capture_output=True)
        else:
            for path in paths:
                path.chmod(path.stat().st_mode | 0o200)  # so that the folder can be deleted


def case_readonly(suite: Suite, ref: Reference) -> list[Row]:
    with read_only_copy(ref.snapshot, suite.root / "read_only") as how:
        if how is None:
            return [
                Row(
                    "read-only OUT",
                    "chmod a-w",
                    None,
                    "not testable as root without mount: chmod does not stop root",
                )
            ]
        return [refused_row(suite, "read-only OUT", how, suite.root / "read_only", "cannot write")[0]]


def case_nan(suite: Suite, ref: Reference) -> list[Row]:
    import h5py

    ws = suite.workspace("nan_demo", ref.snapshot)
    with h5py.File(first_demo(ws), "r+") as handle:
        handle["data/demo_0/actions"][1, 0] = float("nan")
    what = "a NaN in demo_0's actions of a demo file (h5py)"
    rows = [refused_row(suite, "NaN actions in a demo file", what, ws, "NaN")[0]]
    for key, name in (("joint_states", "observations"), ("actions", "actions")):
        ws = suite.workspace(f"nan_batch_{key}", ref.snapshot)
        done = suite.run(ws, TRAIN, patch=NAN_BATCH.format(key=key))
        line = one_line(done)
        problem = latest_loads(ws / "run")  # stage 1's epoch-0 checkpoint, from before the NaN, loads finite
        results = read_json(ws / "run" / "results.json")
        ok = (
            done.code == 2 and line is not None and "nan" in line.lower() and problem is None
            and pointer(ws / "run") == SNAPSHOT_AT + 1 and (results or {}).get("status") == "running"
        )  # fmt: skip
        what = f"a NaN in {key} of every training batch (a patch in the child); the same command"
        rows.append(Row(f"NaN in a training batch's {name}", what, ok, suite.show(seen(done, line))))
    return rows


def case_config(suite: Suite, ref: Reference) -> list[Row]:
    """An edited config.json (its digest kept): `spread eval` refuses it; the same command restores it."""
    ws = suite.workspace("config_edited", ref.ws)
    path = ws / "run" / "config.json"
    config = json.loads(path.read_text())
    config["eval"]["n_episodes"] += 1  # a valid value, which the run did not use
    path.write_text(json.dumps(config, indent=2) + "\n")
    before = tree(ws / "run")
    done = suite.run(ws, [*EVAL, "--out", "eval_out"])
    line = one_line(done)
    ok = (
        done.code == 2 and line is not None and "run/config.json" in line and "digest" in line
        and not changed(before, ws / "run") and not (ws / "eval_out").exists()
    )  # fmt: skip
    what = "`eval.n_episodes` of a complete run's config.json raised by one (a valid value); `spread eval`"
    rows = [Row("edited config.json", what, ok, suite.show(seen(done, line)))]
    again = suite.run(ws, TRAIN)
    warning = one_line(again, "warning:")
    restored = read_json(path) == read_json(ref.ws / "run" / "config.json")
    ok = again.code == 0 and warning is not None and "config.json" in warning and restored and ref.same(ws)
    what = "the same edit; the run's `spread train` command: config.json rewritten from results.json"
    rows.append(Row("edited config.json", what, ok, suite.show(seen(again, warning))))
    return rows


# ----------------------------------------------------------------------------------- the suite


def run_suite(out: Path, seed: int = 0, kills: int = 20, cases=CASES) -> list[Row]:
    suite = Suite(Path(out).resolve(), seed)
    try:
        ref = reference(suite)
        runs = {
            "kills": lambda: case_kills(suite, ref, kills),
            "concurrent": lambda: case_concurrent(suite, ref),
            "checkpoint": lambda: case_checkpoint(suite, ref),
            "demo": lambda: case_demo(suite, ref),
            "results": lambda: case_results(suite, ref),
            "disk": lambda: case_disk(suite, ref),
            "readonly": lambda: case_readonly(suite, ref),
            "nan": lambda: case_nan(suite, ref),
            "config": lambda: case_config(suite, ref),
        }
        rows = []
        for name in cases:
            try:
                rows += runs[name]()
            except Exception as exc:  # noqa: BLE001 - a case that breaks the suite is a failed case
                rows.append(Row(name, "the case itself failed", False, f"{type(exc).__name__}: {exc}"))
        return rows
    finally:
        suite.close()


def markdown(rows: list[Row]) -> str:
    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = ["| case | what was done | survived | what the user saw |", "|---|---|---|---|"]
    for row in rows:
        survived = "n/a" if row.survived is None else ("yes" if row.survived else "**no**")
        lines.append(f"| {cell(row.case)} | {cell(row.done)} | {survived} | {cell(row.saw)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kills", type=int, default=20, help="SIGKILLs, spread over the five phases")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {','.join(CASES)}")
    args = parser.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    if set(cases) - set(CASES):
        parser.error(f"unknown case(s) {sorted(set(cases) - set(CASES))}; choose from {', '.join(CASES)}")
    started = time.monotonic()
    with contextlib.ExitStack() as stack:
        out = args.out or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="fault_suite_")))
        rows = run_suite(out, args.seed, args.kills, cases)
    print(markdown(rows))
    tried = [r for r in rows if r.survived is not None]
    failed = [r.case for r in tried if not r.survived]
    print(
        f"\n{len(tried) - len(failed)} of {len(tried)} cases survived ({len(rows) - len(tried)} not testable "
        f"here); --seed {args.seed} --kills {args.kills}; total wall time {time.monotonic() - started:.0f} s"
    )
    for case in failed:
        print(f"open: {case}: {KNOWN_OPEN.get(case, 'see the table')}")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
