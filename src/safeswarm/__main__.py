"""`python -m safeswarm` is the `safeswarm` command."""

import sys

from safeswarm.cli import main

sys.exit(main())
