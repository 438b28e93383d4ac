"""Bounds every input of the system shares (messages, settings, training, evaluation), and the
annotated types that carry them."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

MAX_EPISODE_STEPS = 100_000  # longest episode (7 h at 4 Hz): its reference and its log are held in memory
MAX_ENV_EPISODE_STEPS = 10_000  # longest episode of the RL environment (its reward and error arrays per episode)
MAX_TRAIN_STEPS = 10_000_000  # longest training run: 200 times the paper's, about 1.5 h of PPO on two cores
# The largest price of a solve that rho may take anywhere (training, evaluation, the agent). It is
# far above any step's tracking cost (at most ~1.3e5: 3.33 x (200 mm)^2 across the workspace), so
# no useful rho is refused, and it keeps returns and rewards finite, also in torch's float32.
MAX_RHO = 1e6
# The longest timeout, deadline or wait any setting or message may give, s (11.6 days): beyond
# about 9e9 s Python's waits overflow, and beyond about 2e19 s Zenoh's do.
MAX_WAIT_S = 1e6
WaitSeconds = Annotated[float, Field(gt=0, le=MAX_WAIT_S)]  # every timeout, deadline and wait, s
MAX_ID = 2**63 - 1  # episode ids and seeds fit a signed 64-bit integer, as JSON readers elsewhere hold them
EpisodeId = Annotated[int, Field(ge=0, le=MAX_ID)]
Seed = Annotated[int, Field(ge=0, le=MAX_ID)]
