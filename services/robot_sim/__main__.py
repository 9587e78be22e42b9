"""``python -m services.robot_sim --scenario FILE``: the simulated robot on its own."""

from common.node import run_main
from services.robot_sim.node import main

if __name__ == "__main__":
    run_main(main, None, "robot_sim", __doc__ or "")
