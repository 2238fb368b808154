"""quadnav's shared library: the environment, the network, the wire format and transports.

Importing it registers the Gymnasium environment `QuadNav-v0`, so both
`gymnasium.make("QuadNav-v0")` after `import common` and `gymnasium.make("common:QuadNav-v0")`
work.
"""

import gymnasium as _gym

ENV_ID = "QuadNav-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="common.env:QuadNavEnv")
