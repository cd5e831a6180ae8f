"""``python -m i2c_fg``: the ``i2c-fg`` command (see :mod:`i2c_fg.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
