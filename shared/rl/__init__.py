"""RL trigger of the paper (§III-C): the ``SoftArmTrigger-v0`` environment and its training glue.

Importing this package registers the environment id with Gymnasium.
"""

import gymnasium as gym

ENV_ID = "SoftArmTrigger-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="shared.rl.env:SoftArmTriggerEnv")
