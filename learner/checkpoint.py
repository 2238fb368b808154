"""Tools for a run's checkpoints (the format is `common.protocol.checkpoint`).

    python -m learner.checkpoint export CKPT OUT.pt   # keep only the policy (3.6 MB)

An exported policy file flies with `evaluator --ckpt OUT.pt`; it cannot `--resume` training.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.protocol.checkpoint import CheckpointError, export_policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m learner.checkpoint", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="keep only the policy (for evaluator --ckpt)")
    export.add_argument("src", type=Path, help="a checkpoint file")
    export.add_argument("dst", type=Path, help="where the policy file goes")
    args = parser.parse_args(argv)
    try:
        out = export_policy(args.src, args.dst)
    except CheckpointError as e:
        print(f"checkpoint: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
