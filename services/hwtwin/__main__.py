"""``python -m services.hwtwin``: the real arm's stand-in (Arduino firmware on a pty, OptiTrack over UDP)."""

import sys

from services.hwtwin.service import main

if __name__ == "__main__":
    sys.exit(main())
