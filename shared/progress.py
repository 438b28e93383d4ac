"""Progress bars for long work: shown on a terminal, silent in pipes and tests."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(items: Iterable[T], desc: str, unit: str = "it", total: int | None = None) -> Iterator[T]:
    """Wrap ``items`` in a tqdm bar on stderr when stderr is a terminal."""
    return iter(tqdm(items, desc=desc, unit=unit, total=total, disable=not sys.stderr.isatty(),
                     leave=False, dynamic_ncols=True))


def progress_bar(total: int | None, desc: str, unit: str = "it") -> tqdm:
    """A tqdm bar on stderr, moved by hand (``bar.update(n)``), when stderr is a terminal."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not sys.stderr.isatty(), leave=False, dynamic_ncols=True)
