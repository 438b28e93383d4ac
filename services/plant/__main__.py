"""``python -m services.plant``: the digital twin, or the real arm through its Arduino, on the bus."""

import sys

from services.plant.service import PlantSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(PlantSettings, run))
