"""``python -m unicycle_env.train.eval``: the module form of ``unicycle eval`` (see
:mod:`unicycle_env.train.evaluate`)."""

import sys

from .evaluate import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
