"""``python -m services.controller``: hybrid force-motion control with probe alignment."""

from common.node import run_main
from services.controller.node import main

if __name__ == "__main__":
    run_main(main, None, "controller", __doc__ or "")
