"""``python -m services.estimator``: surface normal and mu estimation (Algorithm 1)."""

from common.node import run_main
from services.estimator.node import main

if __name__ == "__main__":
    run_main(main, None, "estimator", __doc__ or "")
