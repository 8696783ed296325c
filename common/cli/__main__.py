"""`python -m common.cli ...`: the same as `tandem ...`; the launcher starts each service so."""

import sys

from common.cli import main

if __name__ == "__main__":
    sys.exit(main())
