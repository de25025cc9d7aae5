"""Progress of long commands (`tcsm bench`, `tcsm demo`, `tcsm eval`, `tcsm ingest`): a tqdm bar on
a terminal, and otherwise (a log file, CI, a pipe) a plain line every tenth of the work and at the
end, so a log shows how far a run got without a carriage-return mess."""

from __future__ import annotations

import sys
import time

PLAIN_LINES = 10  # lines printed over a run when the stream is not a terminal


class Progress:
    """Counts `done` of `total` `unit`s. The subset of tqdm's interface the commands use: `n`,
    `update`, `set_postfix`, `set_postfix_str`, `close`, and use as a context manager."""

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "it",
        *,
        unit_scale: bool = False,
        leave: bool = True,
        enabled: bool = True,
        stream=None,
    ) -> None:
        self.stream = stream or sys.stderr
        self.total, self.desc, self.unit = total, desc, unit
        self.n = 0
        self.start = time.monotonic()
        self.postfix = ""
        self._every = max(1, total // PLAIN_LINES)
        self._next_line = self._every
        self._bar = None
        self._closed = not enabled  # disabled: counts, prints nothing
        if enabled and self.stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(
                total=total,
                desc=desc,
                unit=unit,
                unit_scale=unit_scale,
                leave=leave,
                file=self.stream,
                dynamic_ncols=True,
            )

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif not self._closed and self._next_line <= self.n < self.total:
            self._next_line = (self.n // self._every + 1) * self._every
            self._line()

    def set_postfix(self, **values) -> None:
        self.set_postfix_str(", ".join(f"{k}={v}" for k, v in values.items()))

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=refresh)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.n and not self._closed:
            self._line()
        self._closed = True

    def _line(self) -> None:
        elapsed = time.monotonic() - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        share = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        print(
            f"{self.desc}: {self.n}/{self.total} {self.unit}s{share}, {elapsed:.0f} s, {rate:.1f} "
            f"{self.unit}s/s" + (f", {self.postfix}" if self.postfix else ""),
            file=self.stream,
            flush=True,
        )

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
