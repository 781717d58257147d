"""Where the lockstep's two programs run, chosen while they run: one CPU, or a CPU each with a busy-poll.

The lockstep hands a frame over twice per frame. With both programs on one CPU a hand-over is
a context switch; with a CPU each it is the wake-up of the other CPU, unless both busy-poll,
which skips the wake-up and lets the autopilot's link services overlap the vehicle's physics.
Which is faster depends on the host: on the project's virtual machines a busy-polling pair on
two CPUs ran 47-56x while one CPU gave 30x, and an hour later, with the host slow to run a
virtual CPU, the other way round (docs/performance.md). So ``mmc-sitl --cpu auto`` (its default
at ``--speedup 0``) starts both programs on one CPU and tries the other placement in timed
trials: :class:`AdaptivePlacement`.

Both programs run the same trials at the same frames: a trial is scheduled by the frame's
vehicle time, which both ends share, and judged on the wall-clock length of the same windows
of frames, which both ends measure within a hand-over of each other. No message is needed for
them to agree; should they disagree once (the two placements within the measurement's jitter
of the margin), the next trial settles it.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Callable, Sequence

__all__ = ["PAIR", "SPLIT", "AdaptivePlacement", "parse_adapt"]

log = logging.getLogger(__name__)

#: Both programs on one CPU, no busy-poll.
PAIR = "pair"
#: The vehicle on one CPU, the autopilot on another, both busy-polling.
SPLIT = "split"
#: The busy-poll of the split placement: longer than a frame's round trip.
SPLIT_SPIN_S = 0.002


def parse_adapt(text: str) -> tuple[int, int, int]:
    """``--cpu-adapt P,V,A``: the pair's CPU, then the vehicle's and the autopilot's CPU when split.

    Raises
    ------
    ValueError
        Unless three CPU numbers >= 0, V and A different.
    """
    try:
        cpus = tuple(int(part) for part in text.split(","))
    except ValueError:
        cpus = ()
    if len(cpus) != 3 or min(cpus) < 0 or cpus[1] == cpus[2]:
        raise ValueError(f"expected three CPU numbers P,V,A with V and A different, got {text!r}")
    return cpus


class AdaptivePlacement:
    """Keeps one program of the lockstep in the faster of the two placements, from timed trials.

    Call :meth:`frame` with the vehicle time of every frame. From time to time a trial times a
    window of frames with both programs on one CPU (:data:`PAIR`), then one with a CPU each
    (:data:`SPLIT`), and keeps the split if it took at most ``margin`` of the pair's time, else
    the pair. Both ends are in the same placement during both windows whatever they chose
    before, so that a trial's verdict can differ between them only when the two placements are
    within the jitter of the margin, and the next trial decides again. After a trial that left
    the placement as it was the next comes twice as late (up to ``max_backoff`` times ``period``).

    Parameters
    ----------
    role : {0, 1}
        0 for the vehicle, 1 for the autopilot (which CPU of ``split_cpus`` is its own).
    pair_cpu : int
        The CPU of both programs in the :data:`PAIR` placement (where they start).
    split_cpus : (int, int)
        The vehicle's and the autopilot's CPUs in the :data:`SPLIT` placement.
    set_spin : callable
        ``set_spin(seconds)``: this program's busy-poll before each receive (0: none), e.g.
        :meth:`firmware_py.interface.transport.DatagramEndpoint.set_spin`.
    frame_us : int
        The unit of the schedule (vehicle µs; the same at both ends whatever the frame rate).
    window, settle, period : int
        Frames timed in each placement, frames let pass after a move before timing, units
        between trials.
    margin : float
        The split is kept if its window took at most this fraction of the pair's.
    max_backoff : int
    spin_s : float
        The busy-poll of the split placement.
    pin, clock : callable, optional
        ``pin(cpus)`` moves this process (default: ``os.sched_setaffinity(0, cpus)``); ``clock()``
        is the wall clock in seconds (default ``time.perf_counter``). For tests.
    """

    def __init__(self, role: int, pair_cpu: int, split_cpus: Sequence[int], set_spin: Callable[[float], None],
                 frame_us: int = 4000, window: int = 250, settle: int = 10, period: int = 1250,
                 margin: float = 0.9, max_backoff: int = 16, spin_s: float = SPLIT_SPIN_S,
                 pin: Callable | None = None, clock: Callable[[], float] | None = None) -> None:
        if role not in (0, 1):
            raise ValueError(f"role must be 0 (vehicle) or 1 (autopilot), got {role!r}")
        if frame_us <= 0 or window < 1 or settle < 0 or period < 1 or max_backoff < 1 or not 0.0 < margin < 1.0:
            raise ValueError("adaptive placement: frame_us, window, period and max_backoff must be positive, "
                             "settle >= 0 and margin within (0, 1)")
        self.role = role
        self.cpus = {PAIR: {int(pair_cpu)}, SPLIT: {int(split_cpus[role])}}
        self._set_spin = set_spin
        self.frame_us = int(frame_us)
        self.window, self.settle, self.period = int(window), int(settle), int(period)
        self.margin, self.max_backoff, self.spin_s = float(margin), int(max_backoff), float(spin_s)
        self._pin = pin if pin is not None else (lambda cpus: os.sched_setaffinity(0, cpus))
        self._clock = clock if clock is not None else time.perf_counter
        #: The placement this program keeps between trials.
        self.placement = PAIR
        #: Each trial: (unit it ended at, the placement kept, seconds per frame in the pair, in the split).
        self.trials: list[tuple[int, str, float, float]] = []
        self._every = self.period
        self._step = 0  # where in a trial: 0 between trials, 1-4 the pair's settling and window, the split's
        self._next = self.window  # the first trial after a window of frames where they start
        self._mark = (0, 0.0)
        self._pair_s = 0.0
        self._apply(PAIR)

    def _apply(self, placement: str) -> None:
        self._pin(self.cpus[placement])
        self._set_spin(self.spin_s if placement == SPLIT else 0.0)

    def frame(self, t_us: int) -> None:
        """The program is at the frame of vehicle time ``t_us`` (call once per frame, in order)."""
        n = t_us // self.frame_us
        if n < self._next:
            return
        step = self._step
        if step == 0:  # a trial: the pair first
            if self.placement != PAIR:
                self._apply(PAIR)
            self._step, self._next = 1, n + self.settle
        elif step == 1:
            self._mark, self._step, self._next = (n, self._clock()), 2, n + self.window
        elif step == 2:
            self._pair_s = self._per_frame(n)
            self._apply(SPLIT)
            self._step, self._next = 3, n + self.settle
        elif step == 3:
            self._mark, self._step, self._next = (n, self._clock()), 4, n + self.window
        else:
            self._decide(n, self._per_frame(n))

    def _per_frame(self, n: int) -> float:
        return (self._clock() - self._mark[1]) / max(1, n - self._mark[0])

    def _decide(self, n: int, split_s: float) -> None:
        pair_s = self._pair_s
        chosen = SPLIT if split_s <= self.margin * pair_s else PAIR
        self.trials.append((n, chosen, pair_s, split_s))
        if chosen != self.placement:
            self._every = self.period
            (log.info if self.role == 0 else log.debug)(
                "placement: %s (%s): %.0f us per frame in the split, %.0f in the pair", chosen,
                self._describe(chosen), split_s * 1e6, pair_s * 1e6)
        else:
            self._every = min(self._every * 2, self.period * self.max_backoff)
            log.debug("placement: %s kept: %.0f us per frame in the split, %.0f in the pair; next trial in %d frames",
                      chosen, split_s * 1e6, pair_s * 1e6, self._every)
        self.placement = chosen
        if chosen != SPLIT:  # the trial ends in the split
            self._apply(chosen)
        self._step, self._next = 0, n + self._every

    def _describe(self, placement: str) -> str:
        cpu = next(iter(self.cpus[placement]))
        if placement == PAIR:
            return f"both programs on CPU {cpu}"
        return f"{'vehicle' if self.role == 0 else 'autopilot'} on CPU {cpu}, busy-poll {self.spin_s * 1e3:g} ms"
