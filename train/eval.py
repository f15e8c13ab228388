"""``python -m train.eval``: the module form of ``unicycle eval`` (see :mod:`train.evaluate`)."""

import sys

from .evaluate import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
