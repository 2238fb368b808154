"""The simulation: the paper's street task rebuilt in PyBullet, as Gymnasium's `QuadNav-v0`.

- `env`: the environment (a template of small hooks: command, fly, observe, reward, end);
- `scene`: what a street scene is, the splits, scene files;
- `layouts`: the procedural layouts of each split, from a place id;
- `quadcopter`: the force-driven rigid body and its cascaded velocity/yaw controller;
- `camera`: the forward depth camera;
- `navigator`: the turn that faces the goal.

Importing this package registers the environment, so both `gymnasium.make("QuadNav-v0")`
after `import common.sim` and `gymnasium.make("common.sim:QuadNav-v0")` work.
"""

import gymnasium as _gym

ENV_ID = "QuadNav-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="common.sim.env:QuadNavEnv")
