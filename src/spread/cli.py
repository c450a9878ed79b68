"""The `spread` command line: one sub-command per user task.

Each sub-command is a module of ``spread.commands`` (a thin application over the engine packages,
which import no command) exposing ``add_arguments(parser)`` and ``run(args) -> int``; this file only
dispatches, and imports a module only when its command runs (so `spread --help` stays fast and an
optional extra is needed only by the command that uses it).

The project's own errors (every exception class defined in a ``spread`` module: ConfigError,
CheckpointError, DemoFileError, RunLockError, ...) reach the user as one line,
``spread <cmd>: error: <message>``, and exit status 2; ``--debug`` (before or after the command) or
``SPREAD_DEBUG=1`` shows the traceback instead. So does a disk that is full, read-only or not ours
to write (an OSError such as ENOSPC or EROFS), and a path no file system can look up (ENAMETOOLONG,
ELOOP): the user's to fix, not a bug. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys
import warnings

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "quickstart": ("spread.commands.quickstart", "demos, a short Sequential/ER/SPREAD comparison, a report"),
    "train": ("spread.commands.train", "learn a task stream with one method and write OUT/results.json"),
    "record": ("spread.commands.record", "record scripted demonstrations into LIBERO-format HDF5 files"),
    "report": ("spread.commands.report", "tables and figures like the paper's from run folders"),
    "eval": ("spread.commands.eval", "evaluate a saved policy on any benchmark and write OUT/eval.json"),
    "sweep": ("spread.commands.sweep", "a grid of runs (benchmarks x methods x seeds), on Ray or in turn"),
    "convert": ("spread.commands.convert", "demos from LIBERO-layout HDF5 to a LeRobotDataset, or back"),
    "selftest": ("spread.commands.selftest", "a few-second check that the installation works"),
}


DEBUG_HELP = "show tracebacks instead of one-line errors (or SPREAD_DEBUG=1)"


def debug_enabled() -> bool:
    """True under `spread --debug` or SPREAD_DEBUG=1: show tracebacks, not one-line errors."""
    return os.environ.get("SPREAD_DEBUG", "").strip() not in ("", "0")


def is_project_error(exc: BaseException) -> bool:
    """An error type of this project (defined in a ``spread`` module), whose message is for the user."""
    return any(cls.__module__.split(".")[0] == "spread" for cls in type(exc).__mro__)


DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM})


def is_disk_error(exc: BaseException) -> bool:
    """A write the disk refused (full, read-only, no permission), from any library."""
    return isinstance(exc, OSError) and exc.errno in DISK_ERRNOS


# a path no file system resolves: one the user typed (a name too long, a symlink loop), never the code's
PATH_ERRNOS = frozenset({errno.ENAMETOOLONG, errno.ELOOP})


def is_path_error(exc: BaseException) -> bool:
    """A path that cannot be looked up at all (ENAMETOOLONG, ELOOP), from any library."""
    return isinstance(exc, OSError) and exc.errno in PATH_ERRNOS


_default_formatwarning = warnings.formatwarning
_PACKAGE = os.path.dirname(os.path.abspath(__file__)) + os.sep


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    # its own warnings name what they are about: a spread category, or a plain one raised in its code
    ours = category is UserWarning and os.path.abspath(filename).startswith(_PACKAGE)
    if ours or category.__module__.split(".")[0] == "spread":
        return f"warning: {message}\n"
    return _default_formatwarning(message, category, filename, lineno, line)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spread", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = False
    while argv and argv[0] == "--debug":
        debug = True
        argv.pop(0)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    if argv[0] == "--version":
        from spread import __version__

        print(__version__)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        parser.error(f"unknown command {name!r}; choose from {', '.join(COMMANDS)}")
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    sub_parser = argparse.ArgumentParser(prog=f"spread {name}", description=help_text)
    module.add_arguments(sub_parser)
    sub_parser.add_argument(  # after the command too: `spread train ... --debug`
        "--debug", action="store_true", help=DEBUG_HELP
    )
    # options and positionals in any order: `spread train ... --out run data.demo_dir=X --preset quick`
    args = sub_parser.parse_intermixed_args(rest)
    debug = debug or args.debug
    previous_debug, previous_format = os.environ.get("SPREAD_DEBUG"), warnings.formatwarning
    if debug:  # for the command's own error handling and the processes it starts, too
        os.environ["SPREAD_DEBUG"] = "1"
    warnings.formatwarning = _one_line_warning
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:  # a second Ctrl-C: what was written last is intact
        if debug_enabled():
            raise
        print(f"spread {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug_enabled() or not (is_project_error(exc) or is_disk_error(exc) or is_path_error(exc)):
            raise
        status = getattr(exc, "exit_status", 2)  # a stop on request (a signal) is not an error
        message = " ".join(str(exc).split())  # h5py's messages span lines
        print(f"spread {name}: {'error: ' if status == 2 else ''}{message}", file=sys.stderr)
        return status
    finally:
        warnings.formatwarning = previous_format
        if debug:
            if previous_debug is None:
                os.environ.pop("SPREAD_DEBUG", None)
            else:
                os.environ["SPREAD_DEBUG"] = previous_debug


if __name__ == "__main__":
    sys.exit(main())
