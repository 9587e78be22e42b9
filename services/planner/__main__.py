"""``python -m services.planner``: plans the timed trajectory and serves it."""

from common.node import run_main
from services.planner.node import main

if __name__ == "__main__":
    run_main(main, None, "planner", __doc__ or "")
