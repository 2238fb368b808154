"""What the roles share, in parts that do not import each other's heavy dependencies.

- `common.spec`: the facts every part agrees on (observation, actions, step limit, cameras);
- `common.sim`: the simulation, `QuadNav-v0` (PyBullet, Gymnasium);
- `common.protocol`: what crosses the network or the disk (wire format, routes, checkpoints);
- `common.transport`: the network (Zenoh, and an in-memory bus for one-process clusters);
- `common.contracts`: the interfaces between roles, on one screen;
- `common.network`, `common.ensemble`, `common.devices`: the Q-network, several flying as
  one, and the device and precision names;
- `common.config`, `common.schedule`: the training configuration, and the rules learner and
  actors share (replay ratio, pacing, ε);
- `common.cli`, `common.runtime`: command lines and process plumbing.

Importing `common` imports nothing else; `import common.sim` registers the environment.
"""
