"""``python -m services.replay``: re-publish a recording."""

import sys

from services.replay.service import ReplaySettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(ReplaySettings, run))
