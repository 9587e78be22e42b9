"""``python -m dashboards``: the live Rerun dashboard."""

import sys

from dashboards.node import main

if __name__ == "__main__":
    sys.exit(main())
