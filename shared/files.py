"""Files written whole or not at all.

Each file is first written beside its place as ``<name>.part``, then renamed into place (a rename
within one directory is atomic on POSIX), so a process killed while writing leaves the old file,
or none, and a ``.part`` file, never half of the new one.
"""

from __future__ import annotations

from pathlib import Path


def part_of(path: Path) -> Path:
    """Where ``path`` is written before it is renamed into place: ``<name>.part`` beside it."""
    return path.with_name(path.name + ".part")


def write_text_atomically(path: Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` whole, creating its directory; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    part = part_of(path)
    part.write_text(text, encoding="utf-8")
    part.replace(path)
    return path


def write_together(files: dict[Path, str]) -> None:
    """Write every file aside first, then rename them all into place: a kill while they are written
    leaves whole files (the old ones, or the new ones once renamed), never half of one."""
    for path, text in files.items():
        part_of(path).write_text(text, encoding="utf-8")
    for path in files:
        part_of(path).replace(path)
