"""Tools for a run's checkpoints (the format is `common.protocol.checkpoint`).

    python -m learner.checkpoint export CKPT OUT.pt        # keep only the policy (3.6 MB)
    python -m learner.checkpoint export --online CKPT OUT.pt  # the value network, not its average
    python -m learner.checkpoint export-onnx CKPT OUT.onnx # the network as ONNX, + OUT.json

An exported policy file flies with `evaluator --ckpt OUT.pt`; it cannot `--resume` training.
An ONNX file runs without PyTorch (ONNX Runtime, for one): uint8 input `obs` (N, 4, 80, 80),
float32 output `q_values` (N, 13). Its JSON sidecar says how to fly it: the action table, the
camera, the step limit and how the navigator's turn joins the action's (docs/policy.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common.network import export_onnx
from common.protocol.checkpoint import CheckpointError, export_policy, load_policy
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
    parser = argparse.ArgumentParser(prog="python -m learner.checkpoint", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="keep only the policy (for evaluator --ckpt)")
    onnx = sub.add_parser("export-onnx", help="the network as ONNX, with a JSON sidecar")
    export.add_argument("--online", action="store_true",
                        help="the value network, even where the run kept its moving average "
                             "(policy_ema), which flies otherwise: to test the two apart")
    for p in (export, onnx):
        p.add_argument("src", type=Path, help="a checkpoint file")
        p.add_argument("dst", type=Path, help="where the exported file goes")
    args = parser.parse_args(argv)
    try:
        if args.command == "export":
            written = [export_policy(args.src, args.dst, online=args.online)]
        else:
            written = list(write_onnx(args.src, args.dst))
    except (CheckpointError, RuntimeError, OSError) as e:
        print(f"checkpoint: error: {e}", file=sys.stderr)
        return 2
    for path in written:
        size = path.stat().st_size
        print(f"wrote {path} ({size / 1e6:.1f} MB)" if size > 1e5 else
              f"wrote {path} ({size / 1e3:.1f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
