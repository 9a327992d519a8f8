"""The `vtfset` console script. It imports the command line inside a guard, so a Ctrl-C while the
libraries load (seconds, on a cold disk) exits 130 with one line instead of a traceback, and a reader
that closes the pipe (`vtfset status W --json | head`) ends the command quietly."""

import os
import sys

EXIT_INTERRUPTED = 130


def main() -> int:
    try:
        from .cli import main as cli_main

        code = cli_main()
        sys.stdout.flush()
        return code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # Nothing is left to say to the reader; point stdout at /dev/null so the interpreter's
        # own final flush does not complain either.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
