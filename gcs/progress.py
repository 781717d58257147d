"""A plain-text progress bar on stderr (no dependency).

On a terminal the bar is redrawn in place (carriage return), at most ten times a second;
into a file or a pipe (CI logs) it writes a full line only when the percentage has moved
by ``log_step`` or the phase text changed, so logs stay short and readable::

    fly [###########.................]  39%  t 21.4/55 s  flying the mission
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import TextIO

__all__ = ["ProgressBar"]


class ProgressBar:
    """Progress of ``total`` units on a text stream.

    Parameters
    ----------
    total : float
        Value of a complete job (> 0).
    label : str
        Shown before the bar.
    stream : text stream, optional
        Default ``sys.stderr``.
    width : int
        Bar characters.
    enabled : bool
        False: draw nothing (all calls are no-ops).
    log_step : float
        Percentage step between lines when the stream is not a terminal.
    """

    def __init__(self, total: float, label: str = "", stream: TextIO | None = None, width: int = 28,
                 enabled: bool = True, log_step: float = 10.0) -> None:
        self.total = float(total) if total > 0 else 1.0
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = int(width)
        self.enabled = enabled
        self.log_step = float(log_step)
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self._last_draw = 0.0
        self._last_logged: float | None = None
        self._last_text = None
        self._last_phase: str | None = None
        self._line_len = 0
        self._closed = False

    def _line(self, value: float, text: str) -> str:
        fraction = min(max(value / self.total, 0.0), 1.0)
        filled = int(round(fraction * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        head = f"{self.label} " if self.label else ""
        return f"{head}[{bar}] {fraction * 100.0:4.0f}%  {text}".rstrip()

    def update(self, value: float, text: str = "", phase: str | None = None) -> None:
        """Show ``value`` (of ``total``) and a short status ``text``.

        ``phase`` (optional) names the current step: off a terminal, a new phase always
        gets a line.
        """
        if not self.enabled or self._closed:
            return
        now = time.monotonic()
        percent = 100.0 * min(max(value / self.total, 0.0), 1.0)
        if self.tty:
            if now - self._last_draw < 0.1 and text == self._last_text:
                return
            line = self._line(value, text)
            line = line[:shutil.get_terminal_size((120, 24)).columns - 1]
            pad = max(0, self._line_len - len(line))
            self.stream.write("\r" + line + " " * pad)
            self._line_len = len(line)
        else:
            if (self._last_logged is not None and percent - self._last_logged < self.log_step
                    and phase == self._last_phase):
                return
            self._last_phase = phase
            self._last_logged = percent
            self.stream.write(self._line(value, text) + "\n")
        self._last_draw = now
        self._last_text = text
        self.stream.flush()

    def close(self, text: str = "") -> None:
        """Draw the final state (full bar if ``text`` is given) and end the line."""
        if not self.enabled or self._closed:
            return
        if self.tty:
            line = self._line(self.total, text) if text else ""
            pad = max(0, self._line_len - len(line))
            self.stream.write("\r" + line + " " * pad + "\n")
        elif text:
            self.stream.write(self._line(self.total, text) + "\n")
        self.stream.flush()
        self._closed = True

    def __enter__(self) -> "ProgressBar":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
