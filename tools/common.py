"""Small helpers shared by subcommands: progress bars, JSON output, degree formatting, option types."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def progress(it: Iterable[T], *, total: int | None = None, desc: str = "", enabled: bool = True,
             unit: str = "it") -> Iterator[T]:
    """A tqdm progress bar on stderr when it is a terminal (and ``enabled``); plain iteration otherwise."""
    if not enabled or not sys.stderr.isatty():
        yield from it
        return
    from tqdm import tqdm

    yield from tqdm(it, total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)


def add_remap_option(p: argparse.ArgumentParser) -> None:
    """The ``--remap OLD:=NEW`` option (repeatable); a malformed item, or two remaps of one topic or onto one
    topic, is a usage error (exit 2) at parsing."""
    p.add_argument("--remap", action=_RemapAction, default=[], metavar="OLD:=NEW", type=_remap_item,
                   help="rename an input topic (repeatable)")


class _RemapAction(argparse.Action):
    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        items = [*getattr(namespace, self.dest, []), values]
        olds = [i.split(":=", 1)[0] for i in items]
        news = [i.split(":=", 1)[1] for i in items]
        for what, names in (("from", olds), ("onto", news)):
            dup = next((n for n in names if names.count(n) > 1), None)
            if dup is not None:
                parser.error(f"argument --remap: two remaps {what} {dup}")
        setattr(namespace, self.dest, items)


def _number_option(text: str, cast: Any, ok: Any, what: str) -> Any:
    """``cast(text)`` when ``ok`` of it, else an argparse usage error (exit 2) saying it must be ``what``."""
    try:
        v = cast(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if cast is int else 'a number'}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"{text!r} must be {what}")
    return v


def finite_float(text: str) -> float:
    """An argparse ``type``: a finite number."""
    return float(_number_option(text, float, math.isfinite, "a finite number"))


def nonnegative_int(text: str) -> int:
    """An argparse ``type``: an integer >= 0."""
    return int(_number_option(text, int, lambda v: v >= 0, ">= 0"))


def mcap_path(text: str) -> str:
    """An argparse ``type``: a log file name ending in ``.mcap`` (``batch``, ``report`` and Foxglove find logs by
    it: ``simulate x.txt`` had written an MCAP log and ``x.txt.truth.csv``)."""
    if not text.endswith(".mcap"):  # (lower case: the truth CSV beside it and batch's *.mcap go by it)
        raise argparse.ArgumentTypeError(f"{text!r}: an MCAP log's name ends in .mcap")
    return text


def int_in(lo: int, hi: int) -> Any:
    """An argparse ``type``: an integer in ``lo..hi``."""
    def check(text: str) -> int:
        return int(_number_option(text, int, lambda v: lo <= v <= hi, f"an integer in {lo}..{hi}"))
    return check


def nonnegative_float(text: str) -> float:
    """An argparse ``type``: a finite number >= 0."""
    return float(_number_option(text, float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"))


def positive_float(text: str) -> float:
    """An argparse ``type``: a finite number > 0."""
    return float(_number_option(text, float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0"))


def _remap_item(item: str) -> str:
    from logs.reader import parse_remap

    try:
        parse_remap([item])
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from e
    return item


def _clean(obj: Any) -> Any:
    """Make an object JSON-safe: NaN/Inf become null, numpy scalars/arrays become Python values."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _clean(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


def print_json(obj: Any) -> None:
    """One JSON object on stdout (NaN -> null)."""
    print(json.dumps(_clean(obj), indent=2, allow_nan=False))


def dumps_json(obj: Any) -> str:
    return json.dumps(_clean(obj), indent=2, allow_nan=False)


def deg(x_rad: float) -> float:
    return math.degrees(x_rad)
