"""What every benchmark prints about the machine it ran on: its load and its speed at that moment.

The project's machines are shared virtual machines whose speed changes by a factor of two
from one minute to the next, with the load average unchanged: a figure is only comparable with
one taken at a similar reference time (docs/performance.md quotes it with each figure).
"""

from __future__ import annotations

import os
import time

__all__ = ["describe_host", "reference_loop_s"]


def reference_loop_s() -> float:
    """Wall-clock seconds of 10^7 additions in a Python loop (0.74-1.7 s on the project's VMs)."""
    start = time.perf_counter()
    total = 0
    for i in range(10_000_000):
        total += i
    return time.perf_counter() - start


def describe_host(reference: bool = True) -> str:
    """``load average a b c on N cores``, and the reference loop's time unless ``reference`` is False."""
    text = f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores"
    if reference:
        text += f"; reference loop {reference_loop_s():.2f} s"
    return text
