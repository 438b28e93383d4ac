"""``python -m services.agent``: the event-triggered DeePC loop on the bus."""

import sys

from services.agent.service import AgentSettings, run
from services.shell import main

if __name__ == "__main__":
    sys.exit(main(AgentSettings, run))
