"""What every `firefleet` command shares at its command line: one-line errors, checked ranges.

A configuration or flag error is one line on stderr naming the flag or key, and exit status
2, never a traceback (`OneLineParser`, `fail`). Numeric flags take checked types, so a
negative or zero period is refused by the parser with the flag's name.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import NoReturn

EXIT_USAGE = 2
EXIT_NOT_CONFIGURED = 78
"""sysexits' EX_CONFIG: the configuration is valid but not fit to run (an example file, a
drone with no id). Like 2, the systemd units list it in RestartPreventExitStatus=: retrying
cannot fix it, the operator must."""
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
"""`--log-level` choices (use `type=str.upper` so `info` works too)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error: "prog: error: argument --x: ... (see --help)"."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def fail(prog: str, message: str, code: int = EXIT_USAGE) -> int:
    """Print `prog: message` as one line on stderr and return `code` (for `return fail(...)`)."""
    text = " ".join(str(message).split())
    print(f"{prog}: {text}", file=sys.stderr)
    return code


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: a long-running command's main loop waits on it, so
    Ctrl-C and `systemctl stop` both end it through the same orderly shutdown (no
    KeyboardInterrupt unwinding through a Zenoh callback). Call it from the main thread."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _number(kind: type, low: float, inclusive: bool, what: str):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {kind.__name__} value: {text!r}") from None
        if v != v or v in (float("inf"), float("-inf")) or (v < low if inclusive else v <= low):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return v

    parse.__name__ = kind.__name__
    return parse


positive_float = _number(float, 0.0, False, "> 0")
"""argparse type: a finite float > 0 (periods, timeouts, sizes)."""
nonnegative_float = _number(float, 0.0, True, ">= 0")
positive_int = _number(int, 1, True, ">= 1")
nonnegative_int = _number(int, 0, True, ">= 0")
