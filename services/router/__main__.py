"""``python -m services.router``: a Zenoh router without zenohd."""

import sys

from services.router.service import RouterSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(RouterSettings, run))
