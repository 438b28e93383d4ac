"""``python -m services.solver``: SVD-DeePC plans on request."""

import sys

from services.shell import main
from services.solver.service import SolverSettings, run

if __name__ == "__main__":
    sys.exit(main(SolverSettings, run))
