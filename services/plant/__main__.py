"""``python -m services.plant``: the digital twin on the bus."""

import sys

from services.plant.service import PlantSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(PlantSettings, run))
