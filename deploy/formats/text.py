"""The one way a format reads a whole text file: UTF-8, and an error of the caller's kind that
names the file, whether it is missing or cannot be read; and the one way a small file is
replaced whole (a reader, or a power cut, sees the old file or the new one, never half)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """`write(tmp)` to a hidden file beside `path`, then rename it over `path`."""
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    tmp.replace(path)


def write_text_atomically(path: Path, text: str) -> None:
    write_atomically(path, lambda p: p.write_text(text, encoding="utf-8"))


def read_text(path: Path, error: type[Exception], missing: str,
              cannot: str = "cannot read") -> str:
    """The file's text; `error(f"{path}: {missing}")` when it does not exist and
    `error(f"{path}: {cannot} (why)")` when it cannot be read as UTF-8 text."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: {cannot} ({e})") from None
