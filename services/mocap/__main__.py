"""``python -m services.mocap``: tip poses from the twin or from OptiTrack (NatNet)."""

import sys

from services.mocap.service import MocapSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(MocapSettings, run))
