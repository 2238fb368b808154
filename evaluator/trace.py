"""Every step of test flights, recorded (`evaluator --trace`), and what the collisions did.

`evaluator --ckpt CKPT --split test-hard --flights 60 --trace` writes, beside the report,
``traces/<checkpoint>.jsonl``: one JSON object per flight, in index order, with how it ended,
its layout (a scene in the scene-file format, docs/scene-format.md) and its exact start, and per
step what the pilot saw and did:

- ``position`` (x, y, z, m; one more than the steps: the start, then after each step),
- ``yaw_deg`` (the heading at each decision), ``navigator_turn_deg`` (the navigator's turn then),
- ``turn_deg`` (the actions' wide turn, `common.spec.action_table`),
- ``action`` (the index into that table) and ``q_values`` (the network's Q-values it
  was chosen from, or, at a step where ``--epsilon`` drew a random action, those it was not;
  absent for the navigator and for a policy service),
- ``clearance_m`` (after the step, to the nearest solid, horizontally at the drone's height)
  and ``reward``.

The flights are the report's own (same seeds, same outcomes): tracing changes nothing that is
flown.

    python -m evaluator.trace RUN/eval-test-hard/traces/flights-000300.jsonl --plot hits.png

prints, for every collision, its last steps: the actions, the net heading change, where the
nearest obstacle of the kind it hit stood (bearing from the heading, distance), and whether it
*weaved*: the network's turn changed side at every one of those steps (left, right, left...),
each taken back by the navigator, so that the drone flew on straight at what it hit. `--plot`
draws the collided flights from above; `--scene-of 37 f37.json` writes flight 37's layout with
its start fixed, which `evaluator --ckpt CKPT --scene f37.json --flights 1` flies again (with
this checkpoint or another).
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import Parser
from common.sim.navigator import wrap_deg
from common.spec import TURN_DEG, action_table

LAST = 4
"""Decisions before a collision that the summary shows (4: the last 4 m of flight)."""


class FlightTrace:
    """Collects one flight's steps as it is flown (`evaluator.protocol.fly`)."""

    def __init__(self, scene: Any, info: dict[str, Any], turn_deg: float = TURN_DEG) -> None:
        self.scene = json.loads(json.dumps(scene.to_dict()))  # lists, as read back from a file
        self.turn_deg = turn_deg
        self.start = [float(v) for v in info["position"]]  # unrounded: `flight_scene` flies it
        self.steps: dict[str, list[Any]] = {
            "position": [_rounded(info["position"])], "yaw_deg": [], "navigator_turn_deg": [],
            "action": [], "q_values": [], "clearance_m": [], "reward": []}

    def decided(self, info: dict[str, Any], navigator_turn_deg: float, action: int,
                q_values: np.ndarray | None) -> None:
        """The decision at a step: where the drone was heading, the navigator's turn, the
        action flown and (a network's) the Q-values it was chosen from."""
        s = self.steps
        s["yaw_deg"].append(round(float(info["yaw_deg"]), 2))
        s["navigator_turn_deg"].append(round(float(navigator_turn_deg), 2))
        s["action"].append(int(action))
        if q_values is not None:  # 9 digits: float32 exactly, so the argmax is the action's
            s["q_values"].append([float(f"{q:.9g}") for q in q_values])

    def stepped(self, info: dict[str, Any], reward: float, clearance_m: float) -> None:
        """What the step led to."""
        self.steps["position"].append(_rounded(info["position"]))
        self.steps["reward"].append(round(float(reward), 4))
        self.steps["clearance_m"].append(round(float(clearance_m), 3)
                                         if math.isfinite(clearance_m) else None)

    def record(self) -> dict[str, Any]:
        steps = {k: v for k, v in self.steps.items() if v or k != "q_values"}
        return {"scene": self.scene, "start": self.start, "turn_deg": self.turn_deg, **steps}


def _rounded(values: Iterable[float]) -> list[float]:
    return [round(float(v), 3) for v in values]


def file_name(label: str) -> str:
    """The trace file of the evaluation called `label`: ``flights-000300.jsonl``,
    ``flights-000300-ensemble-4.jsonl``, ``baseline-navigator.jsonl``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", re.sub(r"\.pt\b", "", label)) + ".jsonl"


def write(path: str | Path, flights: Sequence[Any]) -> Path:
    """Write flown `FlightResult`s that carry traces to `path` as JSON Lines (index order)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for r in flights:
            if r.trace is None:
                raise ValueError(f"flight {r.index} was flown without a trace")
            head = {"index": r.index, "outcome": r.outcome, "hit": r.hit, "steps": r.steps,
                    "total_reward": round(r.total_reward, 4)}
            f.write(json.dumps({**head, **r.trace}, separators=(",", ":")) + "\n")
    return path


def load(path: str | Path) -> list[dict[str, Any]]:
    """A trace file's flights; `ValueError` naming the file and line when one is not a
    flight's record."""
    flights = []
    with Path(path).open() as f:
        for n, line in enumerate(f, 1):
            try:
                flight = json.loads(line)
                if not (isinstance(flight, dict) and {"index", "outcome", "scene", "position",
                                                       "action"} <= flight.keys()):
                    raise ValueError("not a flight's trace")
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n}: not a line of a trace (JSON Lines, evaluator "
                                 f"--trace): {e.msg}") from None
            except ValueError as e:
                raise ValueError(f"{path}:{n}: {e}") from None
            flights.append(flight)
    return flights


def flight_scene(flight: dict[str, Any]) -> dict[str, Any]:
    """A traced flight's layout as a scene file's contents, its start fixed where the flight
    began (`evaluator --scene FILE` flies that flight's place and start again)."""
    scene = json.loads(json.dumps(flight["scene"]))
    x, y, z = flight["start"]
    scene["start"] = {**scene["start"], "x": x, "y_mean": y, "y_std": 0.0, "z": z}
    scene["name"] = f"{scene.get('name') or 'scene'}, flight {flight['index']}"
    return scene


# --- what the collisions did


def flight_turn_deg(flight: dict[str, Any]) -> float:
    """The wide turn of the actions a traced flight flew (15° in traces made before it)."""
    return flight.get("turn_deg", TURN_DEG)


def turn_label(action: int, turn_deg: float = TURN_DEG) -> str:
    """An action as its altitude's initial and the network's turn: ``L+5``, ``U-15``, ``L0``
    (of the actions with the wide turn `turn_deg`)."""
    a = action_table(turn_deg)[action]
    return f"{a.altitude.name[0]}{a.turn_deg:+.0f}" if a.turn_deg else f"{a.altitude.name[0]}0"


def weaves(turns: Sequence[float]) -> bool:
    """The network's turns change side at every step (at least two steps, none straight)."""
    return len(turns) >= 2 and all(a * b < 0 for a, b in zip(turns, turns[1:], strict=False))


@dataclass(frozen=True)
class Collision:
    """A collision's last `LAST` decisions, as `collisions` reads them from a trace."""

    index: int
    hit: str | None
    steps: int
    actions: tuple[str, ...]
    net_turn_deg: float
    """The heading's change over those steps (navigator's and network's turns together)."""
    sightings: tuple[tuple[float, float], ...]
    """At each decision, the nearest obstacle of the hit kind: (bearing from the heading in
    degrees, left positive; distance from the drone in metres) to its centre; empty when
    the hit was not an obstacle (a house, the ground, the ceiling)."""
    weave: bool


def collisions(flights: Iterable[dict[str, Any]], last: int = LAST) -> list[Collision]:
    """Every collided flight's last `last` decisions."""
    out = []
    for f in flights:
        if f["outcome"] != "collision":
            continue
        actions, turn_deg = f["action"][-last:], flight_turn_deg(f)
        turns = [action_table(turn_deg)[a].turn_deg for a in actions]
        nav = f["navigator_turn_deg"][-last:]
        where = f["position"][-last - 1:-1]
        yaw = f["yaw_deg"][-last:]
        obstacle = _nearest(f["scene"], f["hit"], f["position"][-1])
        sightings = () if obstacle is None else tuple(
            (round(wrap_deg(math.degrees(math.atan2(obstacle[1] - p[1], obstacle[0] - p[0])) - h)),
             round(math.hypot(obstacle[0] - p[0], obstacle[1] - p[1]), 1))
            for p, h in zip(where, yaw, strict=True))
        out.append(Collision(index=f["index"], hit=f["hit"], steps=f["steps"],
                             actions=tuple(turn_label(a, turn_deg) for a in actions),
                             net_turn_deg=round(sum(nav) + sum(turns), 1),
                             sightings=sightings, weave=weaves(turns)))
    return out


def _nearest(scene: dict[str, Any], kind: str | None,
             at: Sequence[float]) -> tuple[float, float] | None:
    centres = [o["center"] for o in scene["obstacles"] if o["kind"] == kind]
    return min(centres, key=lambda c: math.hypot(c[0] - at[0], c[1] - at[1]), default=None)


def summary(flights: Sequence[dict[str, Any]], last: int = LAST) -> str:
    """A plain-text account of a trace: outcomes, then one line per collision."""
    outcomes = Counter(f["outcome"] for f in flights)
    hits = collisions(flights, last)
    lines = [f"{len(flights)} flights: " + ", ".join(f"{k} {outcomes[k]}" for k in
                                                       ("goal", "collision", "timeout"))]
    if hits:
        by_kind = Counter(c.hit for c in hits)
        woven = sum(c.weave for c in hits)
        lines.append("collisions by what was hit: " + ", ".join(
            f"{k} {n}" for k, n in by_kind.most_common()))
        lines.append(f"weaving over the last {last} decisions: {woven} of {len(hits)}")
        lines.append(f"{'flight':>6}  {'hit':<7} {'steps':>5}  {'weave':<5} "
                     f"{'net turn':>8}  last actions; (bearing °, distance m) of the obstacle")
        for c in hits:
            seen = " ".join(f"({b:+.0f}°, {d:g} m)" for b, d in c.sightings)
            lines.append(f"{c.index:>6}  {c.hit or '?':<7} {c.steps:>5}  "
                         f"{'yes' if c.weave else 'no':<5} {c.net_turn_deg:>+7.0f}°  "
                         f"{' '.join(c.actions)}; {seen}")
    return "\n".join(lines)


# --- the collided flights from above


def plot(flights: Sequence[dict[str, Any]], path: str | Path, *, limit: int = 12,
         last: int = LAST) -> Path:
    """Draw up to `limit` collided flights from above (houses, obstacles, path, the last
    `last` decisions' turns) into `path` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import patches

    hits = [f for f in flights if f["outcome"] == "collision"][:limit]
    if not hits:
        raise ValueError("no collided flight to draw")
    cols = min(3, len(hits))
    rows = math.ceil(len(hits) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat[len(hits):]:
        ax.axis("off")
    for ax, f in zip(axes.flat, hits, strict=False):
        scene = f["scene"]
        for h in scene["houses"]:
            (x, y), (sx, sy, _) = h["center"], h["size"]
            ax.add_patch(patches.Rectangle((x - sx / 2, y - sy / 2), sx, sy, color="0.85"))
        for o in scene["obstacles"]:
            ax.add_patch(_obstacle_patch(o, patches))
        p, turn_deg = np.asarray(f["position"]), flight_turn_deg(f)
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=1)
        for k in range(max(0, len(f["action"]) - last), len(f["action"])):
            turn = action_table(turn_deg)[f["action"][k]].turn_deg
            ax.plot(*p[k, :2], "o", ms=3, color="tab:green" if turn > 0 else
                    "tab:red" if turn < 0 else "k")
        ax.plot(*p[-1, :2], "x", color="k", ms=8)
        ax.plot(*scene["goal"][:2], "*", color="gold", ms=12, mec="k")
        labels = " ".join(turn_label(a, turn_deg) for a in f["action"][-last:])
        ax.set_title(f"flight {f['index']}: {f['hit']} after {f['steps']} steps ({labels})",
                     fontsize=9)
        ax.set_aspect("equal")
        half = scene["street_width"] / 2
        ax.set_xlim(min(p[:, 0].min(), 0) - 2, scene["goal"][0] + 3)
        ax.set_ylim(-half - 1, half + 1)  # the street and the houses' fronts
        ax.tick_params(labelsize=7)
    fig.suptitle("collided flights from above: the path (blue), the last decisions' turns "
                 "(green left, red right, black straight), the collision (x), the goal (star)",
                 fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _obstacle_patch(o: dict[str, Any], patches: Any) -> Any:
    (x, y), color = o["center"], "tab:brown"
    if o["kind"] == "column":
        return patches.Circle((x, y), o["radius"], color=color)
    if o["kind"] == "cube":
        s = o["size"]
        return patches.Rectangle((x - s / 2, y - s / 2), s, s, color=color)
    # a wall: `length` across the street (along y) at yaw 0, `thickness` along x
    t, length, yaw = o["thickness"], o["length"], math.radians(o.get("yaw_deg", 0.0))
    corner = (x - (t / 2) * math.cos(yaw) + (length / 2) * math.sin(yaw),
              y - (t / 2) * math.sin(yaw) - (length / 2) * math.cos(yaw))
    return patches.Rectangle(corner, t, length, angle=math.degrees(yaw), color=color)


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m evaluator.trace", description=__doc__)
    parser.add_argument("trace", type=Path, help="a trace file (evaluator --trace)")
    parser.add_argument("--last", type=int, default=LAST, metavar="N",
                        help=f"decisions before each collision to show (default {LAST})")
    parser.add_argument("--plot", type=Path, metavar="PNG",
                        help="draw the collided flights from above into this file")
    parser.add_argument("--limit", type=int, default=12, metavar="N",
                        help="collided flights to draw at most (default 12)")
    parser.add_argument("--scene-of", nargs=2, metavar=("FLIGHT", "FILE"),
                        help="write that flight's layout, its start fixed, to this scene file "
                             "(evaluator --scene FILE --flights 1 flies it again)")
    args = parser.parse_args(argv)
    if args.last < 2 or args.limit < 1:
        parser.error("--last must be >= 2 and --limit >= 1")
    try:
        flights = load(args.trace)
    except (OSError, ValueError) as e:
        print(f"python -m evaluator.trace: {e}", file=sys.stderr)
        return 2
    print(summary(flights, args.last))
    if args.scene_of:
        index, path = args.scene_of
        chosen = [f for f in flights if str(f["index"]) == index]
        if not chosen:
            print(f"python -m evaluator.trace: no flight {index} in {args.trace}",
                  file=sys.stderr)
            return 2
        Path(path).write_text(json.dumps(flight_scene(chosen[0]), indent=1) + "\n")
        print(f"wrote flight {index}'s layout and start to {path}")
    if args.plot:
        try:
            print(f"drew {plot(flights, args.plot, limit=args.limit, last=args.last)}")
        except ValueError as e:
            print(f"python -m evaluator.trace: {e}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
