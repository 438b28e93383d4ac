"""``python -m services.trainer``: RL training jobs on request."""

import sys

from services.shell import main
from services.trainer.service import TrainerSettings, run

if __name__ == "__main__":
    sys.exit(main(TrainerSettings, run))
