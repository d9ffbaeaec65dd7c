"""``python -m aqf ...`` (what ``torchrun -m aqf`` and ``accelerate launch -m aqf`` run)."""

import sys

from aqf.cli import main

if __name__ == "__main__":
    sys.exit(main())
