"""The files both runtimes write for a run, written by one function each: metrics.json (the
simulator's `hil sim --out`, the live `hil up`) and choices.csv (the master's decisions, one row
per command or SYNC: `t` in s of task time, `joint` 1..n or 0 for SYNC, `command`)."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Protocol

CHOICES_HEADER = ("t", "joint", "command")  # joint 1..n, 0 = SYNC


def g9(x: float) -> str:
    """A number as the CSV files have it: 9 significant digits."""
    return f"{x:.9g}"


def _json_safe(value: Any) -> Any:
    """NaN and infinities as null (JSON has no such numbers: a strict reader refuses the file)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_metrics(path: Path, metrics: dict, *, nan_as_null: bool) -> None:
    """metrics.json at `path`: keys sorted, indented by 2, a newline at the end. With `nan_as_null`
    (the live runtime's) NaN and infinities are written as null, so that any JSON reader takes the
    file; without (the simulator's, which has always written them so) as Python's json writes them,
    NaN and Infinity."""
    if nan_as_null:
        text = json.dumps(_json_safe(metrics), indent=2, sort_keys=True, allow_nan=False)
    else:
        text = json.dumps(metrics, indent=2, sort_keys=True)
    path.write_text(text + "\n")


class Choice(Protocol):  # master.node.Choice
    t: float
    joint: int  # 0-based; -1 for SYNC
    value: float


def choice_row(choice: Choice) -> list:
    """A choices.csv row of the master's decision."""
    return [g9(choice.t), choice.joint + 1, g9(choice.value)]


class ChoicesCsv:
    """choices.csv, written as the decisions come (the live master streams them) or all at once
    (`write_choices`, the simulator)."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "w", newline="")
        self._rows = csv.writer(self._file, lineterminator="\n")
        self._rows.writerow(CHOICES_HEADER)

    def add(self, choice: Choice) -> None:
        self._rows.writerow(choice_row(choice))

    def add_many(self, choices: Iterable[Choice]) -> None:
        """`add` each, in one write: the rows csv.writer makes of `choice_row`'s fields (numbers,
        which it never quotes)."""
        self._file.write("".join(f"{c.t:.9g},{c.joint + 1},{c.value:.9g}\n" for c in choices))

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> ChoicesCsv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_choices(path: Path, choices: Iterable[Choice]) -> None:
    """choices.csv with every decision in `choices`."""
    with ChoicesCsv(path) as rows:
        for choice in choices:
            rows.add(choice)
