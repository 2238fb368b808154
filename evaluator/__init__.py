"""The evaluator: the paper's test-flight protocol and reports (paper §IV, docs/design.md §4).

- `metrics`: one flight's result, the per-checkpoint metrics, the `Evaluation` record;
- `policy`: what flies -- a checkpoint's network (checked) or a baseline;
- `protocol`: the flights, seeded per flight, over `spawn`ed worker processes;
- `report`: report.json / report.md and the paper's Fig. 3 and Fig. 4;
- `evaluate`: one evaluation end to end (flights -> report);
- `follow`: `evaluator --follow`, checkpoints evaluated as the learner writes them;
- `main`: the `evaluator` command.
"""
