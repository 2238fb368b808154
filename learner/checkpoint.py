"""Tools for a run's checkpoints (the format is `common.protocol.checkpoint`).

    python -m learner.checkpoint export CKPT OUT.pt        # keep only the policy (3.6 MB)
    python -m learner.checkpoint export --online CKPT OUT.pt  # the value network, not its average
    python -m learner.checkpoint export --ensemble 4 CKPT OUT.pt  # CKPT and the 3 before it, as one
    python -m learner.checkpoint export-onnx CKPT OUT.onnx # the network as ONNX, + OUT.json

An exported policy file flies with `evaluator --ckpt OUT.pt`; it cannot `--resume` training.
With `--ensemble K` it holds CKPT and the K-1 networks saved before it in its run
(checkpoints and policy snapshots), which fly as one: each action the argmax of the mean of
their Q-values, in the evaluator, `quadnav serve` and the ONNX export alike.
An ONNX file runs without PyTorch (ONNX Runtime, for one): uint8 input `obs` (N, 4, 80, 80),
float32 output `q_values` (N, 13). Its JSON sidecar says how to fly it: the action table, the
camera, the step limit and how the navigator's turn joins the action's (docs/policy.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from common.cli import Parser, positive_int
from common.network import export_onnx
from common.protocol.checkpoint import (
    ensemble_members,
    export_ensemble,
    export_policy,
    load_policy,
)
from common.runtime import atomic_write


def write_onnx(src: str | Path, dst: str | Path) -> tuple[Path, Path]:
    """Export checkpoint `src`'s network to `dst` (ONNX) and its card to `dst` with `.json`."""
    policy = load_policy(src)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(policy.network(), dst)
    sidecar = atomic_write(dst.with_suffix(".json"), json.dumps(policy.card(), indent=2) + "\n")
    return dst, sidecar


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m learner.checkpoint", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="keep only the policy (for evaluator --ckpt)")
    onnx = sub.add_parser("export-onnx", help="the network as ONNX, with a JSON sidecar")
    export.add_argument("--online", action="store_true",
                        help="the value network, even where the run kept its moving average "
                             "(policy_ema), which flies otherwise: to test the two apart")
    export.add_argument("--ensemble", type=positive_int, default=1, metavar="K",
                        help="the checkpoint and the K-1 networks saved before it in its run, "
                             "flying as one (the mean of their Q-values; default 1)")
    for p in (export, onnx):
        p.add_argument("src", type=Path, help="a checkpoint file")
        p.add_argument("dst", type=Path, help="where the exported file goes")
    args = parser.parse_args(argv)
    if args.command == "export" and args.online and args.ensemble > 1:
        parser.error("--online goes with one checkpoint, not an --ensemble")
    try:
        if args.command == "export" and args.ensemble > 1:
            written = [export_ensemble(ensemble_members(args.src, args.ensemble), args.dst)]
        elif args.command == "export":
            written = [export_policy(args.src, args.dst, online=args.online)]
        else:
            written = list(write_onnx(args.src, args.dst))
    except (ValueError, RuntimeError, OSError) as e:  # CheckpointError is a ValueError
        print(f"checkpoint: error: {e}", file=sys.stderr)
        return 2
    for path in written:
        size = path.stat().st_size
        print(f"wrote {path} ({size / 1e6:.1f} MB)" if size > 1e5 else
              f"wrote {path} ({size / 1e3:.1f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
