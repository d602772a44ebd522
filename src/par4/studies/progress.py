"""Progress of a study: a tqdm bar with ETA and status counts on a terminal, plain periodic lines otherwise.

Nothing at all with ``quiet=True``.  Progress goes to stderr, so that a
report on stdout stays clean.
"""

from __future__ import annotations

import sys
import time
from collections import Counter

__all__ = ["Progress"]


class Progress:
    """Counts finished runs by status and shows them.

    Parameters
    ----------
    total : int
        Runs the study will have done at the end (finished ones included).
    done : int
        Runs already finished (a resumed study).
    label : str
        What is counted (shown first on each line).
    quiet : bool
        Show nothing.
    stream : file, optional
        Where to write (stderr).
    interval : float
        Least seconds between plain lines (when the stream is not a terminal):
        a line is written when a chunk finishes, at most one per interval.
    counts : mapping, optional
        Statuses of the runs already finished (a resumed study), counted from the start.
    """

    def __init__(
        self,
        total: int,
        *,
        done: int = 0,
        label: str = "study",
        quiet: bool = False,
        stream=None,
        interval: float = 5.0,
        counts=None,
    ):
        self.total, self.done, self.label, self.quiet = int(total), int(done), label, quiet
        self.stream = stream if stream is not None else sys.stderr
        self.interval = interval
        self.counts: Counter = Counter(counts or {})  # a resumed study's: the stored runs' statuses
        self.t0 = time.monotonic()
        self.start_done = self.done
        self._last = 0.0
        self._bar = None
        if quiet:
            return
        tty = getattr(self.stream, "isatty", lambda: False)()
        if tty:
            from tqdm import tqdm

            self._bar = tqdm(
                total=self.total,
                initial=self.done,
                desc=label,
                unit="run",
                file=self.stream,
                dynamic_ncols=True,
                smoothing=0.1,
                postfix=self._status_text() or None,  # a resumed study's stored counts, from the first draw
            )
        else:
            self._line(force=True)

    def _status_text(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items(), key=lambda kv: -kv[1]))

    def _line(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        el = now - self.t0
        new = self.done - self.start_done
        rate = new / el if el > 0 else 0.0
        left = self.total - self.done
        eta = f"{left / rate:.0f} s" if rate > 0 else "?"
        pct = 100.0 * self.done / self.total if self.total else 100.0
        st = self._status_text()
        print(
            f"{self.label}: {self.done}/{self.total} runs ({pct:.0f} %), {rate:.1f} runs/s, "
            f"elapsed {el:.0f} s, ETA {eta}" + (f"; {st}" if st else ""),
            file=self.stream,
            flush=True,
        )

    def update(self, statuses) -> None:
        """Count a finished chunk's runs, given their statuses."""
        statuses = list(statuses)
        self.counts.update(statuses)
        self.done += len(statuses)
        if self.quiet:
            return
        if self._bar is not None:
            # the counts first: update() redraws the bar (at most every 0.1 s), counts and all
            self._bar.set_postfix_str(self._status_text(), refresh=False)
            self._bar.update(len(statuses))
        else:
            self._line(force=self.done >= self.total)

    def close(self) -> None:
        """End the bar (or write the last line)."""
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.close()
        elif self.done < self.total:
            self._line(force=True)
