"""`python -m bowdend`: the `bowdend` command, for an environment whose scripts are not on PATH
(a venv not activated, systemd's ExecStart= with the interpreter)."""

import sys

from bowdend.cli import main

if __name__ == "__main__":
    sys.exit(main())
