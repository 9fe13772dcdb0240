"""`python -m srcloc ...`: the same command line as the `srcloc` script."""

import sys

from srcloc.cli import main

sys.exit(main())
