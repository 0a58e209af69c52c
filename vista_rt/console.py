"""The CLI's output layer: the only place in vista-rt that writes to stdout.

Results and tables go to stdout; errors go to stderr as one line ``vista-rt: error: ...``.
Logs (structlog) go to stderr as well, so stdout stays clean for piping (``vista-rt config
show > my.yaml``).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import TextIO

PROG = "vista-rt"


def _cell(value: object) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        return f"{value:.4g}"
    if value is None:
        return "-"
    return str(value)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


class Console:
    """Writes lines and tables to ``out`` and one-line errors to ``err``."""

    def __init__(self, out: TextIO | None = None, err: TextIO | None = None) -> None:
        self._out = out
        self._err = err

    @property
    def out(self) -> TextIO:
        return self._out if self._out is not None else sys.stdout

    @property
    def err(self) -> TextIO:
        return self._err if self._err is not None else sys.stderr

    def line(self, text: str = "") -> None:
        """One line (or a block of lines) of normal output."""
        self.out.write(text if text.endswith("\n") else text + "\n")
        self.out.flush()

    def text(self, text: str) -> None:
        """Text written as is (help pages, YAML documents)."""
        self.out.write(text)
        self.out.flush()

    def table(self, headers: Sequence[str], rows: Sequence[Sequence[object]], title: str | None = None) -> None:
        """A plain-text table; numbers are right-aligned, floats shown with 4 significant digits."""
        cells = [[_cell(v) for v in row] for row in rows]
        width = len(headers)
        for i, row in enumerate(cells):
            if len(row) != width:
                raise ValueError(f"table row {i} has {len(row)} cells, expected {width} (one per header)")
        widths = [max([len(h)] + [len(r[c]) for r in cells]) for c, h in enumerate(headers)]
        numeric = [bool(rows) and all(_is_number(r[c]) or r[c] is None for r in rows) for c in range(width)]

        def fmt(row: Sequence[str]) -> str:
            parts = [v.rjust(w) if num else v.ljust(w) for v, w, num in zip(row, widths, numeric, strict=True)]
            return "  ".join(parts).rstrip()

        lines = []
        if title:
            lines.append(title)
        lines.append(fmt(list(headers)))
        lines.append("  ".join("-" * w for w in widths))
        lines.extend(fmt(r) for r in cells)
        self.line("\n".join(lines))

    def error(self, message: str) -> None:
        """``vista-rt: error: <message>`` on stderr, one line per line of ``message``."""
        for part in str(message).splitlines() or [""]:
            self.err.write(f"{PROG}: error: {part}\n")
        self.err.flush()

    def note(self, message: str) -> None:
        """A short human note on stderr (``vista-rt: <message>``), e.g. "interrupted"."""
        self.err.write(f"{PROG}: {message}\n")
        self.err.flush()
