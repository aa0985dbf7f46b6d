"""What the command-line tools share: the exit codes and an argument parser that uses them."""
from __future__ import annotations

import argparse
import sys

__all__ = ["EXIT_OK", "EXIT_NOT_CERTIFIED", "EXIT_USAGE", "EXIT_RUNTIME", "EXIT_INTERRUPTED", "Parser", "fail"]

#: 0 done (nlc.run: the run finished, whatever its status; nlc.verify: certified)
EXIT_OK = 0
#: nlc.verify: not certified (unknown, counterexamples or a refused premise); a bug's traceback is 1 too
EXIT_NOT_CERTIFIED = 1
#: bad input: one line on stderr, no traceback (``nlc.errors.UsageError``)
EXIT_USAGE = 2
#: the run or the proof could not go on (``nlc.errors.RunFailure``)
EXIT_RUNTIME = 3
#: Ctrl-C (the checkpoint is kept)
EXIT_INTERRUPTED = 130


class Parser(argparse.ArgumentParser):
    """``argparse`` whose own errors exit with :data:`EXIT_USAGE`, as the tools' do."""

    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def fail(message: str, code: int = EXIT_USAGE) -> int:
    """Print ``error: message`` on stderr; the exit code."""
    print(f"error: {message}", file=sys.stderr)
    return code
