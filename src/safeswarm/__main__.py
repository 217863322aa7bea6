"""`python -m safeswarm` is the `safeswarm` command."""

import sys

from safeswarm.cli import main

# Guarded: worker processes started by spawn (`reproduce --jobs`) import this module again as
# `__mp_main__`, and must not run the command a second time.
if __name__ == "__main__":
    sys.exit(main())
