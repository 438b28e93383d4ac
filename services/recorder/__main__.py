"""``python -m services.recorder``: record the bus to MCAP."""

import sys

from services.recorder.service import RecorderSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(RecorderSettings, run))
