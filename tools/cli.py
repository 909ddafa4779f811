"""``fieldroll``: one program, many subcommands.

Each subcommand lives in its own module ``tools/<name>.py`` (``tools/bench/<name>.py`` for ``bench``)
that defines ``HELP`` (one line), ``EXAMPLE`` (a command line), ``configure(parser)`` and
``run(args) -> int``. Modules keep heavy imports (OpenCV, matplotlib) inside ``run`` so that
``fieldroll --help`` is fast.

Exit codes: 0 success, 1 failure (bad input, failed registration, not replayable), 2 bad usage,
130 interrupted (143 on SIGTERM; both discard the unfinished output). Errors are one line on stderr;
``-v`` adds the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
import traceback
import warnings
from collections.abc import Iterator, Mapping, Sequence
from types import ModuleType

from tools import __version__

# (subcommand, module). A module that is not present in this build is simply not offered.
COMMANDS: list[tuple[str, str]] = [
    ("simulate", "tools.simulate"),
    ("replay", "tools.replay"),
    ("evaluate", "tools.evaluate"),
    ("report", "tools.report"),
    ("register", "tools.register"),
    ("scene-match", "tools.scene_match"),
    ("import", "tools.importers.cli"),
    ("calibrate", "tools.calibrate"),
    ("doctor", "tools.doctor"),
    ("batch", "tools.batch"),
    ("demo", "tools.demo"),
]
BENCHES: list[tuple[str, str]] = [
    ("registration", "tools.bench.registration"),
    ("surf", "tools.bench.surf"),
    ("fusion", "tools.bench.fusion"),
    ("anchors", "tools.bench.anchors"),
    ("scene", "tools.bench.scene"),
    ("replay-speed", "tools.bench.replay_speed"),
    ("batch", "tools.bench.batch"),
    ("faults", "tools.bench.faults"),
]


class CliError(Exception):
    """A one-line user-facing error (exit 1)."""


class UsageError(CliError):
    """A bad option value found after parsing (exit 2, as argparse's own usage errors): a value out of range,
    an unknown choice checked at run time, an option of another mode. Bad *input* (files, logs, configuration
    files) stays a :class:`CliError` or ``ValueError`` (exit 1)."""


@contextlib.contextmanager
def usage_errors(flags: Mapping[str, str] | None = None) -> Iterator[None]:
    """Turn the ``ValueError`` of validating options (e.g. a configuration built from them) into a
    :class:`UsageError`; a message that starts with a configuration field's name (``ratio: ...``) names the
    option instead (``--ratio: ...``) when ``flags`` maps the field to it."""
    try:
        yield
    except UsageError:
        raise
    except ValueError as e:
        msg = str(e)
        head, sep, rest = msg.partition(":")
        if sep and flags and head in flags:
            msg = f"{flags[head]}:{rest}"
        raise UsageError(msg) from e


def _load(module: str) -> ModuleType | None:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            return None
        raise


def _add(sub: argparse._SubParsersAction, name: str, mod: ModuleType) -> None:
    example = getattr(mod, "EXAMPLE", "")
    p = sub.add_parser(
        name, help=mod.HELP, description=mod.HELP + (f"\n\nexample:\n  {example}" if example else ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # SUPPRESS: not given here leaves the top-level -v (fieldroll -v CMD ...) as it is
    p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks and warnings in full")
    mod.configure(p)
    p.set_defaults(_run=mod.run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fieldroll",
        description="Roll angle of agricultural machinery from monocular registration fused with a MEMS IMU.",
        epilog="example:\n  fieldroll demo -o demo_out", formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"fieldroll {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="show tracebacks and warnings in full (also "
                        "after the command)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS:
        mod = _load(module)
        if mod is not None:
            _add(sub, name, mod)
    bench = sub.add_parser("bench", help="benchmarks (accuracy and speed), see `fieldroll bench --help`",
                           description="benchmarks (accuracy and speed): the figures of the README and the notes",
                           epilog="example:\n  fieldroll bench replay-speed --workdir /tmp/fieldroll-bench --json",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH")
    for name, module in BENCHES:
        mod = _load(module)
        if mod is not None:
            _add(bench_sub, name, mod)
    def bench_help(a: argparse.Namespace) -> int:
        bench.print_help()
        return 2

    bench.set_defaults(_run=bench_help)
    return parser


def _is_opencv_error(e: BaseException) -> bool:
    """A ``cv2.error`` (an input OpenCV cannot process; checked by name: the CLI does not import OpenCV)."""
    return type(e).__name__ == "error" and type(e).__module__.split(".")[0] == "cv2"


def _opencv_message(e: BaseException) -> str:
    """The part of a ``cv2.error`` text after ``error:`` on one line (without OpenCV's source path)."""
    text = " ".join(str(e).split())
    return text.split(" error: ", 1)[-1] if " error: " in text else text


def _format_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                    line: str | None = None) -> str:
    return f"fieldroll: warning: {message}\n"


OPENCV_QUIET = "FATAL"
"""OpenCV's log level without ``-v``: its "[ WARN:...]" lines (libtiff on every GeoTIFF tag) and "[ERROR:...]" lines
(which would make our one-line errors three) are not fieldroll's output."""


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV at :data:`OPENCV_QUIET` for the command, unless the user has set ``OPENCV_LOG_LEVEL`` otherwise:
    through the environment (read when the subcommand first imports cv2), and, when cv2 is already imported (an
    in-process caller), through its logging API, put back afterwards."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", OPENCV_QUIET)
    log = getattr(getattr(sys.modules.get("cv2"), "utils", None), "logging", None)
    if os.environ["OPENCV_LOG_LEVEL"] != OPENCV_QUIET or log is None:
        yield
        return
    before = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_FATAL)
    try:
        yield
    finally:
        log.setLogLevel(before)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    verbose = bool(getattr(args, "verbose", False))
    if not verbose:
        warnings.formatwarning = _format_warning  # type: ignore[assignment]
    from logs.abort import abort_requested, clear_abort, request_abort
    from logs.errors import LogError

    caught: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        caught.append(signum)
        request_abort()  # outputs are discarded even if the KeyboardInterrupt below gets swallowed somewhere
        raise KeyboardInterrupt

    clear_abort()
    in_main = threading.current_thread() is threading.main_thread()
    # Ctrl-C and a polite kill (SIGTERM: a job scheduler, systemd, `timeout`) both discard the unfinished
    # output's temporary file; SIGTERM then exits 143 (128 + 15) as a process killed by it would
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
    interrupted = False
    try:
        with contextlib.nullcontext() if verbose else _quiet_opencv():
            rc = int(args._run(args))
    except KeyboardInterrupt:
        rc, interrupted = 130, True
    except BrokenPipeError:  # `fieldroll evaluate LOG | head`: the reader left; nothing to say to it
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        except OSError:
            pass  # stdout is not a file descriptor (captured in-process): nothing will be flushed to it
        rc = 141  # 128 + SIGPIPE, as a shell tool killed by it
    except Exception as e:
        if isinstance(e, (CliError, LogError, ValueError, OSError)):
            msg = str(e)
        elif isinstance(e, MemoryError):
            msg = "out of memory (an input or a setting too large?)"
        elif _is_opencv_error(e):
            msg = f"OpenCV: {_opencv_message(e)}"
        else:
            raise  # a bug: the traceback is the report
        if verbose:
            traceback.print_exc()
        print(f"fieldroll: error: {msg}", file=sys.stderr)
        rc = 2 if isinstance(e, UsageError) else 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if interrupted or caught or abort_requested():  # (a nested main, e.g. demo's replay, said it already)
        clear_abort()
        term = signal.SIGTERM in caught
        print("fieldroll: terminated" if term else "fieldroll: interrupted", file=sys.stderr)
        return 143 if term else 130
    return rc


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
