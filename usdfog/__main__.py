import os
import signal
import sys

# Until the CLI is imported and has its handlers (cli.main), SIGINT and SIGTERM end the process at
# once: nothing has been read or written yet, and an interrupted import would print a traceback.
signal.signal(signal.SIGINT, signal.SIG_DFL)
signal.signal(signal.SIGTERM, signal.SIG_DFL)

from .cli import interrupted, main  # noqa: E402


def run():
    code = main()
    if interrupted():
        # main has removed what the run had begun to write and said so on one line; the
        # interpreter's teardown after an interrupt can only add noise (nanobind's leak report for
        # OpenImageIO objects the interrupted frames held, seen once in a CI run), so end here.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
