"""What crosses the network or the disk between roles, and nothing else.

- `wire`: the wire format, schema version 7 (msgpack, documented so a peer can be written
  from it); imports neither the simulator nor torch;
- `routes`: the key space under a namespace, and each topic's route (key, codec, congestion);
- `checkpoint`: the checkpoint file format (torch, `weights_only`), written by the learner and
  read by the evaluator.
"""
