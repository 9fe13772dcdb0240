"""`python -m srcloc.cli ...`: the same command line as the `srcloc` script."""

import sys

from srcloc.cli import main

sys.exit(main())
