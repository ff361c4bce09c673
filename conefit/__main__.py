"""`python -m conefit`: the same command line as the `conefit` script."""

import sys

from ._cli import main

if __name__ == "__main__":
    sys.exit(main())
