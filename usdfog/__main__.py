import signal
import sys

# Until the CLI is imported and has its handlers (cli.main), SIGINT and SIGTERM end the process at
# once: nothing has been read or written yet, and an interrupted import would print a traceback.
signal.signal(signal.SIGINT, signal.SIG_DFL)
signal.signal(signal.SIGTERM, signal.SIG_DFL)

from .cli import main  # noqa: E402


def run():
    sys.exit(main())


if __name__ == "__main__":
    run()
