"""The one progress bar (homing.deploy.formats.progress): plain lines every 10% where stderr is
not a terminal, carriage-return redraws where it is; and no other progress code in the tree."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from homing.deploy.formats.progress import Progress, progress_text

ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_not_a_terminal_prints_a_line_every_ten_percent_and_no_carriage_return() -> None:
    stream, clock = io.StringIO(), FakeClock()
    with Progress(1000, "homing-train", unit="samples", stream=stream, clock=clock) as bar:
        for _ in range(1000):
            bar.update(1)
            clock.t += 0.01
    text = stream.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 10  # 10%, 20%, ... 100%; closing repeats nothing
    assert lines[0] == "homing-train: 100/1000 samples (10%, 1 s)"
    assert lines[-1] == "homing-train: 1000/1000 samples (100%, 10 s)"
    assert [int(re.search(r"\((\d+)%", line).group(1)) for line in lines] == \
        list(range(10, 101, 10))


@pytest.mark.parametrize("total", [1, 3, 7, 10_000])
def test_line_count_is_bounded_whatever_the_steps(total: int) -> None:
    stream = io.StringIO()
    with Progress(total, "views", stream=stream) as bar:
        for _ in range(total):
            bar.update()
    lines = stream.getvalue().splitlines()
    assert 1 <= len(lines) <= 11
    assert lines[-1].startswith(f"views: {total}/{total} (100%")


def test_big_steps_and_an_early_stop() -> None:
    stream = io.StringIO()
    bar = Progress(100, "flight", unit="frames", stream=stream)
    bar.update(35)           # one line, although it crosses 10, 20 and 30%
    bar.update(2)            # still in the 30s: nothing
    bar.close()              # cut off: the closing line says where it stopped
    bar.close()
    bar.update(50)           # after close: nothing
    assert stream.getvalue().splitlines() == ["flight: 35/100 frames (35%, 0 s)",
                                              "flight: 37/100 frames (37%, 0 s)"]


def test_every_percent_is_configurable_and_checked() -> None:
    stream = io.StringIO()
    with Progress(100, "x", stream=stream, every_percent=25) as bar:
        for _ in range(100):
            bar.update()
    assert len(stream.getvalue().splitlines()) == 4
    with pytest.raises(ValueError, match="every_percent"):
        Progress(10, "x", stream=io.StringIO(), every_percent=0)


def test_disabled_writes_nothing() -> None:
    stream = io.StringIO()
    with Progress(10, "x", stream=stream, enabled=False) as bar:
        bar.update(10)
    assert stream.getvalue() == ""


def test_a_terminal_gets_redraws_at_most_every_half_second() -> None:
    stream, clock = Terminal(), FakeClock()
    with Progress(100, "homing-train", stream=stream, clock=clock) as bar:
        for _ in range(100):
            bar.update()
            clock.t += 0.02          # 2 s in all: about 4 redraws, then the final one
    text = stream.getvalue()
    assert text.endswith("\rhoming-train: 100/100 (100%, 2 s)\n")
    assert text.count("\n") == 1
    assert 4 <= text.count("\r") <= 6


def test_text() -> None:
    assert progress_text("a", 1, 4, "", 2.4) == "a: 1/4 (25%, 2 s)"
    assert progress_text("a", 0, 0, "views", 0.0) == "a: 0/0 views (100%, 0 s)"


def test_no_other_progress_bar_in_the_tree() -> None:
    """Every progress bar goes through Progress: no carriage returns or tqdm elsewhere."""
    offenders = []
    for folder in ("deploy", "train", "sitl", "firmware_bridge", "bench"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "progress.py":
                continue
            text = path.read_text()
            if re.search(r"\\r(?!\\n)", text) or "tqdm" in text:
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []
