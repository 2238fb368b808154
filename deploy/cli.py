"""`quadnav`: the user's front door.

`quadnav demo` flies the navigator alone (action "go forward" every step) and reports how often
the obstacles stop it; `quadnav up` (the local cluster) arrives with the evaluator (issue 4).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.actions import FORWARD
from common.env import QuadNavEnv
from common.scene import Scene


def demo(flights: int, split: str, seed: int, camera: str, out: Path) -> dict[str, float]:
    """Fly the navigator alone; print a summary, plot the first flights top-down."""
    env = QuadNavEnv(split=split, camera=camera)
    outcomes, tracks = [], []
    try:
        env.reset(seed=seed)
        for _ in tqdm(range(flights), desc=f"navigator-only flights ({split})", unit="flight"):
            _, info = env.reset()
            track, total, steps = [info["position"]], 0.0, 0
            while True:
                _, reward, terminated, truncated, info = env.step(FORWARD)
                track.append(info["position"])
                total, steps = total + reward, steps + 1
                if terminated or truncated:
                    break
            outcome = ("collision" if info["collided"] else
                       "goal" if info["reached_goal"] else "timeout")
            outcomes.append((outcome, steps, total / steps))
            if len(tracks) < 4:
                tracks.append((env.scene, np.array(track), outcome))
    finally:
        env.close()
    rates = {k: sum(o[0] == k for o in outcomes) / flights
             for k in ("collision", "goal", "timeout")}
    print(f"\n{flights} navigator-only flights on the {split} split (seed {seed}):")
    print(f"  collision {rates['collision']:6.1%}   goal {rates['goal']:6.1%}   "
          f"timeout {rates['timeout']:6.1%}   "
          f"reward/step {np.mean([o[2] for o in outcomes]):+.3f}")
    out.mkdir(parents=True, exist_ok=True)
    plot = out / "navigator_flights.png"
    _plot_tracks(tracks, plot)
    print(f"  top-down plot of the first flights: {plot}")
    return rates


def _plot_tracks(tracks: list[tuple[Scene, np.ndarray, str]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, axes = plt.subplots(1, len(tracks), figsize=(4 * len(tracks), 4), squeeze=False)
    for ax, (scene, track, outcome) in zip(axes[0], tracks, strict=True):
        for h in scene.houses:
            ax.add_patch(Rectangle((h.center[0] - h.size[0] / 2, h.center[1] - h.size[1] / 2),
                                   h.size[0], h.size[1], color="0.8"))
        for o in scene.obstacles:
            if o.kind == "column":
                ax.add_patch(Circle(o.center, o.radius, color="tab:red"))
            else:
                w, d = (o.size, o.size) if o.kind == "cube" else (o.thickness, o.length)
                ax.add_patch(Rectangle((o.center[0] - w / 2, o.center[1] - d / 2), w, d,
                                       angle=o.yaw_deg, rotation_point="center",
                                       color="tab:red"))
        ax.plot(track[:, 0], track[:, 1], "-", color="tab:blue")
        ax.plot(*scene.goal[:2], "*", color="tab:green", markersize=14)
        ax.set(xlim=(-5, scene.goal[0] + 5), ylim=(-scene.street_width / 2 - 2,
               scene.street_width / 2 + 2), aspect="equal", title=f"{scene.name}: {outcome}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="quadnav", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="fly the navigator alone and report collisions")
    d.add_argument("--flights", type=int, default=20, help="number of flights (default 20)")
    d.add_argument("--split", choices=("train", "test"), default="test")
    d.add_argument("--seed", type=int, default=0, help="seed of the flights (default 0)")
    d.add_argument("--camera", choices=("default", "fast"), default="default",
                   help="depth camera mode (default: 256x144 resized, as the paper)")
    d.add_argument("--out", type=Path, default=Path("runs/demo"),
                   help="where the plot goes (default runs/demo)")
    args = parser.parse_args(argv)
    if args.flights < 1:
        parser.error("--flights must be >= 1")
    demo(args.flights, args.split, args.seed, args.camera, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
