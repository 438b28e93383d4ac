"""References by name (``circle``, ``multistep``, ``file:<path.csv>``) and the reader of reference
CSV files, every bad row named by its file line."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

from shared.arm.params import ArmParams
from shared.errors import InputError
from shared.limits import MAX_EPISODE_STEPS
from shared.references import EPISODE_STEPS, check_workspace, circle, multistep

MAX_PATH_CHARS = 4096  # Linux's PATH_MAX: no longer name opens
# a number as a spreadsheet writes one (nan and inf too, which are refused by name later), not
# everything Python's float() takes ("1_0" is 10 to it)
PLAIN_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)", re.IGNORECASE)


def from_csv(path: Path, params: ArmParams) -> np.ndarray:
    """Read a reference CSV with header ``x_mm,y_mm,z_mm`` (one row per step, at most
    :data:`MAX_EPISODE_STEPS`; UTF-8, a byte-order mark allowed) and check it. Only a regular file is read:
    a device or a pipe (``/dev/zero``, a FIFO) could block the reader or fill its memory."""
    if "\x00" in str(path):
        raise InputError("reference", f"{str(path)[:80]!r}: a file name cannot hold a NUL byte")
    if len(str(path)) > MAX_PATH_CHARS:
        raise InputError("reference", f"a file name of {len(str(path))} characters, longer than any this system "
                                      f"opens ({MAX_PATH_CHARS})")
    try:
        if Path(path).exists() and not Path(path).is_file():
            raise InputError(str(path), "not a regular file")
        with Path(path).open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            _check_header(path, reader.fieldnames or [])
            rows, lines, last = [], [], reader.line_num
            for row in reader:
                where = f"{path} line {reader.line_num}"
                if reader.line_num != last + 1:  # the reader skips blank lines: later rows would move a step
                    raise InputError(f"{path} line {last + 1}", "blank line; each line after the header is one step")
                last = reader.line_num
                if len(rows) == MAX_EPISODE_STEPS:
                    raise InputError(str(path), f"more than {MAX_EPISODE_STEPS} rows")
                named = len(reader.fieldnames)
                if None in row:  # more fields than the header names
                    raise InputError(where, f"{named + len(row[None])} fields, the header names {named}")
                if None in row.values():  # fewer
                    given = sum(value is not None for value in row.values())
                    raise InputError(where, f"{given} fields, the header names {named}")
                rows.append(_point(where, row))
                lines.append(reader.line_num)
    except OSError as exc:
        raise InputError(str(path), f"cannot read reference file ({exc.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(str(path), f"not a UTF-8 CSV file ({exc})") from None
    if not rows:
        raise InputError(str(path), "no rows")
    return check_workspace(np.array(rows), params, field=str(path), where=lambda row: f"{path} line {lines[row]}")


def _check_header(path: Path, header: list[str]) -> None:
    """The header names x_mm, y_mm and z_mm, each once (else :class:`InputError` naming the file)."""
    if missing := {"x_mm", "y_mm", "z_mm"} - set(header):
        raise InputError(str(path), f"missing column(s) {sorted(missing)} in the header {','.join(header)!r}; "
                                    "need x_mm,y_mm,z_mm")
    if twice := sorted({name for name in header if header.count(name) > 1}):
        raise InputError(str(path), f"the header names {', '.join(twice)} twice; which one is meant?")


def _point(where: str, row: dict[str, str]) -> list[float]:
    """[x, y, z] mm of a row, each a plain finite number (else :class:`InputError` naming ``where``)."""
    if not all(PLAIN_NUMBER.fullmatch(row[name].strip()) for name in ("x_mm", "y_mm", "z_mm")):
        raise InputError(where, f"not a number in {row}")
    point = {name: float(row[name]) for name in ("x_mm", "y_mm", "z_mm")}
    if bad := [name for name, value in point.items() if not math.isfinite(value)]:
        raise InputError(where, f"{bad[0]} is {row[bad[0]].strip()}, not a finite number")
    return list(point.values())


def by_name(spec: str, params: ArmParams, steps: int = EPISODE_STEPS) -> np.ndarray:
    """``circle`` or ``multistep`` -> (steps, 3) reference in mm; ``file:<path.csv>`` -> the file's
    rows, (rows, 3) mm, whatever ``steps`` is (an episode on a file reference is as long as the file)."""
    if spec == "circle":
        return circle(params, steps)
    if spec == "multistep":
        return multistep(params, steps)
    if spec.startswith("file:"):
        return from_csv(Path(spec[len("file:"):]), params)
    raise InputError("reference", f"unknown reference {spec!r}; use circle, multistep or file:<path.csv>")


def check_spec(spec: str, params: ArmParams, steps: int = EPISODE_STEPS) -> np.ndarray:
    """:func:`by_name`, with any problem (an unknown name, an unreadable or bad file) as one
    :class:`InputError` naming ``reference``."""
    try:
        return by_name(spec, params, steps)
    except InputError as exc:
        if exc.field == "reference":
            raise
        raise InputError("reference", str(exc)) from None
