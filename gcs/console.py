"""What the ground station's commands show on a terminal while they work: a progress bar.

:class:`Progress` is a tqdm bar with the fraction done, the count, the elapsed time, the
estimated time left, the rate and a short status text (the phase, the latest result)::

    fly:  39%|███▉      | 21.4/55 s [00:03<00:05,  6.10s/s], t   21.4 s  flying the mission

It is drawn only on a terminal and only when enabled (``--no-progress`` turns it off): into a
file or a pipe (CI logs, a redirected stderr) it writes nothing. While it is shown, log
records that would go to the console are written above the bar
(``tqdm.contrib.logging.logging_redirect_tqdm``), so logging never breaks a bar line.

Used by ``mmc-gcs fly`` (vehicle seconds) and ``mmc-gcs paper`` (runs); commands with many
runs use it the same way::

    with Progress(len(runs), "campaign", unit="run", enabled=not args.no_progress) as bar:
        for k, run in enumerate(runs):
            result = fly(run)
            bar.update(k + 1, f"{run.key}: {result.status}")
        bar.close(f"{len(runs)} runs")
"""

from __future__ import annotations

import contextlib
import sys
from typing import Callable, TextIO

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

__all__ = ["Progress"]


class _Bar(tqdm):
    """tqdm with the fields ``{count}`` and ``{of}``: the count and the total as :class:`Progress` formats them.

    Redrawn by time only (``miniters=0``), so tqdm's monitor thread, which only lowers
    ``miniters``, is not started: a bar starts no thread (the paper run forks its workers).
    """

    monitor_interval = 0

    def __init__(self, *args, count_format: Callable[[float], str], total_format: Callable[[float], str],
                 **kwargs) -> None:
        self.count_format = count_format
        self.total_format = total_format
        super().__init__(*args, **kwargs)

    @property
    def format_dict(self):
        d = super().format_dict
        d["count"] = self.count_format(d["n"])
        d["of"] = self.total_format(d["total"])
        return d


class Progress:
    """A progress bar of ``total`` units on a terminal; nothing elsewhere.

    Parameters
    ----------
    total : float
        Value of the complete job (> 0; else 1).
    label : str
        Shown before the bar.
    unit : str
        Of the count and the rate (``"s"``, ``"run"``).
    precision : int, optional
        Decimals of the count; None (default): whole units done (``3/10`` while the fourth
        run is under way, whose part still shows in the fraction).
    enabled : bool
        False: draw nothing (all calls are no-ops).
    stream : text stream, optional
        Default ``sys.stderr``; the bar is shown only if it is a terminal.
    min_interval_s : float
        Shortest time between redraws (a new status text is drawn at once).

    Use it as a context manager: console logging goes above the bar from ``__enter__`` on,
    and ``__exit__`` closes the bar (erasing it unless :meth:`close` was given a text).
    """

    def __init__(self, total: float, label: str = "", *, unit: str = "", precision: int | None = None,
                 enabled: bool = True, stream: TextIO | None = None, min_interval_s: float = 0.1) -> None:
        self.total = float(total) if total > 0 else 1.0
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        try:
            tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):  # no isatty, or a closed stream
            tty = False
        #: True if the bar is drawn (enabled, on a terminal).
        self.shown = bool(enabled) and tty
        self._text: str | None = None
        self._closed = False
        self._redirect = contextlib.ExitStack()
        self._bar: _Bar | None = None
        if not self.shown:
            return
        if precision is None:
            count_format, total_format = (lambda n: f"{int(n + 1e-9)}"), (lambda n: f"{n:g}")
        else:
            count_format = total_format = lambda n: f"{n:.{precision}f}"
        counts = "{count}/{of}" + (f" {unit}" if unit else "")
        self._bar = _Bar(total=self.total, desc=label, unit=unit, file=self.stream, dynamic_ncols=True,
                         mininterval=min_interval_s, miniters=0, leave=True, count_format=count_format,
                         total_format=total_format,
                         bar_format="{desc}: {percentage:3.0f}%|{bar}| " + counts + " [{elapsed}<{remaining}, "
                                    "{rate_fmt}]{postfix}")

    def __enter__(self) -> Progress:
        if self.shown and not self._closed:
            self._redirect.enter_context(logging_redirect_tqdm(tqdm_class=_Bar))
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, value: float, text: str = "") -> None:
        """Show ``value`` (of ``total``, clipped to [0, total]) and the status ``text``."""
        if self._bar is None or self._closed:
            return
        value = min(max(float(value), 0.0), self.total)
        changed = text != self._text
        if changed:
            self._text = text
            self._bar.set_postfix_str(text, refresh=False)
        step = value - self._bar.n
        if step > 0.0:
            self._bar.update(step)  # redraws at most every min_interval_s; feeds the rate estimate
            if changed and self._bar.last_print_n != self._bar.n:
                self._bar.refresh()
        elif step < 0.0 or changed:
            self._bar.n = value
            self._bar.refresh()

    def close(self, text: str | None = None) -> None:
        """End the bar: with ``text``, draw it complete with that text and keep it; without, erase it."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._bar is not None:
                if text is None:
                    self._bar.leave = False
                else:
                    self._bar.set_postfix_str(text, refresh=False)
                    self._bar.update(self.total - self._bar.n)
                self._bar.close()
        finally:
            self._redirect.close()
