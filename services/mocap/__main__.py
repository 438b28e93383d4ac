"""``python -m services.mocap``: tip poses from the twin (NatNet later)."""

import sys

from services.mocap.service import MocapSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(MocapSettings, run))
