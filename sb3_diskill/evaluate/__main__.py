"""``python -m sb3_diskill.evaluate``."""

import sys

from sb3_diskill.evaluate.cli import main

if __name__ == "__main__":
    sys.exit(main())
