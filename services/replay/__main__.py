"""``python -m services.replay --recording RUN_DIR``: play a recorded run's robot states and
controller statuses onto the run's keys (in place of robot_sim and the controller)."""

from common.node import run_main
from services.replay.node import add_flags, main

if __name__ == "__main__":
    run_main(main, None, "replay", __doc__ or "", add_flags)
