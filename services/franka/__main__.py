"""``python -m services.franka --scenario FILE [--truth HOST:PORT]``: a real Franka (or
franky-sim) behind the robot interface, at robot.address, its wrist sensor per sensor.source."""

from common.node import run_main
from services.franka.node import add_flags, main

if __name__ == "__main__":
    run_main(main, None, "franka", __doc__ or "", add_flags)
