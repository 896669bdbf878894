"""Progress a person can read: a tqdm bar on stderr with the work done out of the total, the
rate (rollouts/s, steps/s, ...) and an ETA, redrawn at least every :data:`REFRESH_S` seconds even
while one compiled call runs for a minute, so that the elapsed time ticks.

On by default only when stderr is a terminal; ``--progress`` / ``--no-progress`` (or
``TABJAX_PROGRESS=1`` / ``0``) decide otherwise (:func:`enabled`). Off, a :class:`Progress`
draws nothing and its :meth:`Progress.write` prints a line on stderr, so that the commands print
exactly the lines they print without a bar.

The count and the rate come from finished work only (tqdm's smoothed rate); the ETA is what was
left at the last update over that rate, counting down between updates. Within a call
(:meth:`Progress.begin` ... :meth:`Progress.end`) the bar also shows how far the call has got,
estimated from the rate of the latest finished call of the same program (in units of work, e.g.
rollout-steps) and labelled ``est.``.
"""
from __future__ import annotations

import functools
import os
import sys
import threading
import time

from tqdm import tqdm

from tabjax._util.text import say

ENV = "TABJAX_PROGRESS"
REFRESH_S = 2.0          # the bar is redrawn at least this often
THREAD_NAME = "tabjax-progress"
# tqdm's default layout, with "rollouts" after the count, a rate that reads "420 rollouts/s" (or
# "12.5 s/step" below one per second) and an ETA that counts down between updates
BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} {unit}s [{elapsed}<{eta}, {rate_text}{postfix}]"


def enabled(flag: bool | None = None) -> bool:
    """Whether to draw bars: ``flag`` when given (``--progress`` / ``--no-progress``), else
    TABJAX_PROGRESS when it is set to 1/true/yes/on or 0/false/no/off, else whether stderr is a
    terminal."""
    if flag is not None:
        return bool(flag)
    env = os.environ.get(ENV, "").strip().lower()
    if env in ("1", "true", "yes", "on"):
        return True
    if env in ("0", "false", "no", "off"):
        return False
    try:
        return bool(sys.stderr is not None and sys.stderr.isatty())
    except (AttributeError, ValueError):   # no stream, or a closed one
        return False


class Lines:
    """Progress as lines on stderr, one per unit of work done: ``[i/n] label  (elapsed s, ETA s)``
    (where a command counts a few long units, and no bar is drawn)."""

    def __init__(self, total: int, label: str = ""):
        self.total, self.label, self.done, self.start = total, label, 0, time.perf_counter()

    def step(self, text: str = "") -> None:
        """Count one unit of work and print a line."""
        self.done += 1
        elapsed = time.perf_counter() - self.start
        left = elapsed / self.done * (self.total - self.done) if self.done < self.total else 0.0
        print(f"[{self.done}/{self.total}] {self.label}{text}  ({elapsed:.1f} s, ETA {left:.0f} s)",
              file=sys.stderr, flush=True)


class Progress:
    """A progress bar over ``total`` units (a context manager: closed on exit, also when the body
    raises). ``enabled``: True, False, or None (:func:`enabled` decides). ``initial``: units
    already done (a resumed run's chunks), shown as done but not counted in the rate.

    :meth:`update` counts finished units; :meth:`set_postfix_str` sets the text after the rate;
    :meth:`write` prints a message line above the bar; :meth:`begin` / :meth:`end` bracket one
    long call (the in-call estimate). A daemon thread redraws the bar every ``refresh_s`` s.
    ``on``: whether a bar is drawn; ``leave`` (tqdm's): keep the bar on screen when closed (None:
    unless it is nested in another). ``clock``: the seconds every time shown is read from (the
    rate, the ETA, the elapsed time, the in-call estimate; default ``time.perf_counter``; a test
    passes its own, so that what is drawn does not depend on the machine's speed)."""

    def __init__(self, total: int | None, unit: str = "rollout", desc: str = "", enabled: bool | None = None,
                 initial: int = 0, refresh_s: float = REFRESH_S, leave: bool | None = None, file=None,
                 clock=None):
        self.on = enabled_flag(enabled)
        self._clock = clock or time.perf_counter
        self.bar = None
        self._text, self._call = "", None   # the postfix set by the caller; the call in flight
        self._rates: dict = {}              # key -> (work, seconds) of its latest finished call
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None
        if not self.on:
            return
        # every update redraws (they come once a compiled call, not once a rollout)
        self.bar = bar_class()(total=total, unit=unit, desc=desc or None, initial=initial, file=file or sys.stderr,
                               miniters=1, mininterval=0, dynamic_ncols=True, leave=leave, smoothing=0.3,
                               bar_format=BAR_FORMAT, clock=self._clock)
        self._thread = threading.Thread(target=self._tick, args=(refresh_s,), name=THREAD_NAME, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the caller's side

    def update(self, n: int = 1) -> None:
        """Count ``n`` finished units."""
        if self.bar is not None:
            with self._lock:
                if not self._stop.is_set():
                    self.bar.update(n)

    def set_postfix_str(self, text: str = "") -> None:
        """The text after the rate (e.g. the program that runs, failures so far)."""
        self._text = text
        if self.bar is not None:
            self._redraw()

    def write(self, line: str) -> None:
        """A message line on stderr; with a bar, above it (the bar is drawn again below)."""
        if self.bar is None:
            say(line)
            return
        with self._lock:
            self.bar.write(line, file=self.bar.fp)

    def iterate(self, items):
        """The items, counting one unit as the body of each finishes."""
        for item in items:
            yield item
            self.update(1)

    def begin(self, work: float = 0.0, key: str = "", text: str = "") -> None:
        """A call of ``work`` units of work (e.g. rollout-steps) starts; ``key`` names what runs
        it (calls of one key run at one rate); ``text`` is shown while it runs."""
        self._call = (self._clock(), float(work), key, text)
        if self.bar is not None:
            self._redraw()

    def end(self, n: int = 0) -> None:
        """The call started by :meth:`begin` finished: it completed ``n`` units."""
        if self._call is not None:
            start, work, key, _ = self._call
            self._rates[key] = (work, self._clock() - start)   # the latest: a first call may have compiled
            self._call = None
        if self.bar is not None:
            with self._lock:
                if not self._stop.is_set():
                    self.bar.set_postfix_str(self.postfix(), refresh=False)
                    self.bar.update(n)

    def finish_step(self, text: str, line: str | None) -> None:
        """The end of one unit of work: ``text`` after the bar where it is drawn, else ``line``
        (a progress line on stderr, or None for nothing)."""
        if self.on:
            self.set_postfix_str(text)
            self.end(1)
        elif line is not None:
            print(line, file=sys.stderr, flush=True)

    def estimate(self) -> float | None:
        """The estimated fraction of the call in flight that is done (at most 0.99), from the rate
        of the latest finished call of its key, or None (no call, or none of its key finished:
        another program's rate says little about this one's)."""
        if self._call is None or self._call[2] not in self._rates:
            return None
        start, work, key, _ = self._call
        done, seconds = self._rates[key]
        if not (work > 0 and done > 0 and seconds > 0):
            return None
        return min(0.99, (self._clock() - start) * done / seconds / work)

    def postfix(self) -> str:
        """The text after the rate: the caller's, then the call in flight with its estimate."""
        parts = [self._text] if self._text else []
        if self._call is not None:
            fraction = self.estimate()
            parts.append(self._call[3] + ("" if fraction is None else f" ~{100 * fraction:.0f} % (est.)"))
        return ", ".join(p for p in parts if p)

    def close(self) -> None:
        """Stop the redraws and close the bar (left on screen at its last count)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        with self._lock:
            if self.bar is not None and not self.bar.disable:
                self.bar.set_postfix_str(self._text, refresh=False)
                self.bar.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the thread's side

    def _redraw(self) -> None:
        with self._lock:
            if self.bar is not None and not self._stop.is_set():
                self.bar.set_postfix_str(self.postfix(), refresh=False)
                self.bar.refresh()

    def _tick(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self._redraw()


enabled_flag = enabled   # Progress's own ``enabled`` argument shadows the function's name


def rate_text(rate: float | None, unit: str) -> str:
    """A rate as a person reads it: ``? rollouts/s``, ``420 rollouts/s``, ``3.21 steps/s``,
    ``12.5 s/step`` (below one per second)."""
    if not rate or rate <= 0:
        return f"? {unit}s/s"
    if rate >= 100:
        return f"{rate:.0f} {unit}s/s"
    if rate >= 1:
        return f"{rate:.3g} {unit}s/s"
    return f"{1 / rate:.3g} s/{unit}"


def eta_seconds(left_at_update: float, since_update: float) -> float:
    """The ETA: what was left at the last update (the units left over the rate) less the time
    since; 0 once that has passed (the call takes longer than the rate said)."""
    return max(0.0, left_at_update - since_update)


def sized(value):
    """A terminal's width or height, None where it is unknown (a terminal of size 0 reads -1 or 0;
    tqdm would draw nothing there, None draws its default width)."""
    return value if value is None or value > 0 else None


@functools.cache
def bar_class():
    """tqdm's bar with the ``rate_text`` and ``eta`` fields of :data:`BAR_FORMAT` (tqdm is imported
    when a bar is drawn)."""
    class Bar(tqdm):
        updated_at = None   # the clock's time of the last update

        def __init__(self, *args, clock=time.perf_counter, **kwargs):
            self._clock = clock
            super().__init__(*args, **kwargs)

        # tqdm reads every time (start, elapsed, the rate's intervals) from self._time, which its
        # __init__ sets to time.time: the bar's clock instead
        _time = property(lambda self: self._clock, lambda self, value: None)

        def update(self, n=1):
            self.updated_at = self._clock()
            return super().update(n)

        def display(self, msg=None, pos=None):
            self.ncols, self.nrows = sized(self.ncols), sized(self.nrows)
            return super().display(msg, pos)

        @property
        def format_dict(self):
            d = super().format_dict
            rate, done = d.get("rate"), d["n"] - d.get("initial", 0)
            if rate is None and d.get("elapsed") and done > 0:
                rate = done / d["elapsed"]
            eta = "?"
            if rate and d.get("total") and self.updated_at is not None and done > 0:
                left = eta_seconds((d["total"] - d["n"]) / rate, self._clock() - self.updated_at)
                eta = tqdm.format_interval(left)
            return {**d, "rate_text": rate_text(rate, d.get("unit") or "it"), "eta": eta, "ncols": sized(d.get("ncols")),
                    "nrows": sized(d.get("nrows"))}

    return Bar
