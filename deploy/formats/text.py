"""The one way a format reads a whole text file: UTF-8, and an error of the caller's kind that
names the file, whether it is missing or cannot be read."""

from __future__ import annotations

from pathlib import Path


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
