"""Text that reaches a terminal or a log file: control characters escaped, so no header or folder name can
forge a log line (CR, LF) or drive the terminal (ESC sequences)."""

from __future__ import annotations

import logging
import re

__all__ = ["SafeFormatter", "one_line", "printable"]

# C0 controls but tab, DEL, and the C1 controls (CSI and friends); newlines inside one record included.
_CONTROL = re.compile(r"[\x00-\x08\x0a-\x1f\x7f-\x9f]")


def one_line(text, limit: int = 300) -> str:
    """``text`` on one line (runs of whitespace as one space), at most ``limit`` characters ("..." where cut).

    For exception messages quoted in errors: a library's message can span lines or quote a huge value.
    """
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def printable(text: str) -> str:
    """``text`` with every control character (CR, LF, ESC, ...) written as ``\\xNN``."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", str(text))


class SafeFormatter(logging.Formatter):
    """A formatter whose messages carry no control characters (tracebacks keep their line breaks)."""

    def formatMessage(self, record: logging.LogRecord) -> str:  # noqa: N802 - logging's name
        return printable(super().formatMessage(record))
