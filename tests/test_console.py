"""The progress bar of the ground station's commands (gcs/console.py): drawn on a terminal only, to its end."""

from __future__ import annotations

import io
import logging
import re
import sys
import time

import pytest

from gcs.console import Progress


class Terminal(io.StringIO):
    """A text stream that says it is a terminal (tqdm then draws as on one)."""

    def isatty(self) -> bool:
        return True


def frames(text: str) -> list[str]:
    """What a terminal showed, frame by frame (each redraw starts with a carriage return; padding dropped)."""
    return [f.rstrip() for f in re.split(r"[\r\n]", text) if f.strip()]


def test_the_bar_counts_whole_runs_and_ends_complete_with_the_final_text():
    out = Terminal()
    with Progress(10, "paper", unit="run", stream=out, min_interval_s=0.0) as bar:
        assert bar.shown
        bar.update(3.6, "nominal-lqr   21/55 s")
        time.sleep(0.02)
        bar.update(7.2, "cond3-paper   40/55 s")
        bar.close("10 runs in 3 s")
    shown = frames(out.getvalue())
    assert any(f.startswith("paper:  36%|") and "3/10 run" in f and f.endswith("nominal-lqr   21/55 s")
               for f in shown), shown
    assert any(" 72%|" in f and "7/10 run" in f for f in shown), shown
    last = shown[-1]
    assert last.startswith("paper: 100%|") and "10/10 run" in last and last.endswith("10 runs in 3 s"), last
    assert re.search(r"\[\d\d:\d\d<\d\d:\d\d, +[\d.]+(run/s|s/run)\]", last), last  # elapsed, ETA, rate
    assert out.getvalue().endswith("\n")


def test_a_continuous_count_is_clipped_to_the_total():
    out = Terminal()
    with Progress(55.3, "fly", unit="s", precision=1, stream=out, min_interval_s=0.0) as bar:
        bar.update(21.44, "t   21.4 s  flying the mission")
        bar.update(80.0, "t   80.0 s  landing")
        bar.close("ok at t = 80.0 s")
    shown = frames(out.getvalue())
    assert any(" 39%|" in f and "21.4/55.3 s" in f for f in shown), shown
    assert all("%|" not in f or int(f.split("%|")[0].split()[-1]) <= 100 for f in shown), shown
    assert shown[-1].startswith("fly: 100%|") and "55.3/55.3 s" in shown[-1] and shown[-1].endswith("ok at t = 80.0 s")


def test_closing_without_a_text_erases_the_bar():
    out = Terminal()
    with Progress(5, "fly", stream=out) as bar:
        bar.update(1, "connecting")
    text = out.getvalue()
    assert "connecting" in text
    assert text.rsplit("\r", 1)[-1].strip() == ""  # the last redraw is blank


@pytest.mark.parametrize("stream, enabled", [(io.StringIO(), True), (Terminal(), False)],
                         ids=["not a terminal", "--no-progress"])
def test_nothing_is_written_off_a_terminal_or_when_disabled(stream, enabled):
    with Progress(3, "paper", unit="run", stream=stream, enabled=enabled) as bar:
        assert not bar.shown
        bar.update(1.5, "running")
        bar.close("3 runs in 1 s")
    assert stream.getvalue() == ""


def test_log_records_go_above_the_bar_and_the_handlers_come_back(monkeypatch):
    screen = Terminal()
    monkeypatch.setattr(sys, "stderr", screen)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with Progress(4, "paper", unit="run", min_interval_s=0.0) as bar:
            bar.update(1, "nominal-lqr   10/55 s")
            assert handler not in root.handlers  # redirected while the bar is shown
            logging.getLogger("gcs.flight").warning("the autopilot did not detect the landing")
            bar.update(2, "nominal-paper 20/55 s")
            bar.close("4 runs in 2 s")
        assert handler in root.handlers
    finally:
        root.removeHandler(handler)
    shown = frames(screen.getvalue())
    assert "WARNING: the autopilot did not detect the landing" in shown  # a line of its own, not inside a bar
    after = shown[shown.index("WARNING: the autopilot did not detect the landing") + 1:]
    assert after and all(f.startswith("paper: ") for f in after), after  # the bar is drawn again below it
