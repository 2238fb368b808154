"""Street scenes: a documented schema, the splits, and scene files (`load_scene`).

A scene is plain data (no PyBullet here): houses lining the street, a no-fly ceiling, obstacles
on the path, the start distribution and the goal. The environment builds it in PyBullet.
The file format (JSON or TOML, same fields) is documented in `docs/scene-format.md`.

Coordinates are PyBullet's ENU: x along the street towards the goal, y to the left, z up.

Train/test split (paper §IV-A: tests fly "at the place that quadcopter has not flown
before"): a procedural layout is a pure function of its *place id*; the train split only ever
uses even place ids and the test split only odd ones, so no test layout can be drawn in
training, whatever the seeds (`tests/unit/test_scene.py` also checks 1,000 of each).

The hard splits (`train-hard`, `test-hard`, even and odd place ids the same way) are another
family of layouts, drawn from a random stream of their own: narrower and longer streets, 4-8
obstacles (rows and fields of thin columns, walls at steep angles, obstacles next to the start
and the goal). A hard layout can never equal a standard one (a standard one has 1-3
obstacles), and every hard layout is checked flyable. The generators are in
`common.sim.layouts`.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

SCHEMA_VERSION = 1
SPLITS = ("train", "test", "train-hard", "test-hard")
"""The standard splits first; a hard split is a standard one's name with "-hard"."""
ObstacleKind = Literal["cube", "column", "wall"]

CEILING = 8.0
"""No-fly ceiling height in metres; touching it is a collision. Our choice."""
START_Z = 2.0
"""Start altitude: the paper's AirSim (0, N(0,5), -2) in ENU (paper §IV-B)."""
START_Y_STD = 5.0
"""Standard deviation of the start's lateral position (paper §IV-B)."""


@dataclass(frozen=True)
class House:
    """A box standing on the ground."""

    center: tuple[float, float]
    size: tuple[float, float, float]
    """Extent along x, y and z (height), metres."""


@dataclass(frozen=True)
class Obstacle:
    """Something on the path. `cube`: a box of side `size` on the ground (the paper's white
    cube); `column`: a cylinder of `radius` from the ground to the ceiling; `wall`: a slab of
    `length` (across the street when `yaw_deg` is 0), `height` and `thickness` on the ground."""

    kind: ObstacleKind
    center: tuple[float, float]
    size: float = 0.0
    radius: float = 0.0
    length: float = 0.0
    height: float = 0.0
    thickness: float = 0.0
    yaw_deg: float = 0.0


_COMMON = {"kind", "center", "yaw_deg"}
_SHAPE = {"cube": {"size"}, "column": {"radius"}, "wall": {"length", "height", "thickness"}}


@dataclass(frozen=True)
class Start:
    """Start distribution: (x, N(y_mean, y_std) clipped to ±y_limit, z), facing +x."""

    x: float = 0.0
    y_mean: float = 0.0
    y_std: float = START_Y_STD
    y_limit: float = 9.0
    z: float = START_Z


@dataclass(frozen=True)
class Scene:
    goal: tuple[float, float, float]
    start: Start = field(default_factory=Start)
    houses: tuple[House, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    ceiling: float = CEILING
    street_width: float = 24.0
    name: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["obstacles"] = [{k: v for k, v in o.items() if k in _COMMON or k in _SHAPE[o["kind"]]}
                          for o in d["obstacles"]]
        return {"version": SCHEMA_VERSION, **d}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scene:
        """Validate and build a scene; every problem is a `ValueError` naming the field."""
        data = dict(data)
        version = data.pop("version", SCHEMA_VERSION)
        if version != SCHEMA_VERSION:
            raise ValueError(f"scene schema version {version!r} is not {SCHEMA_VERSION}")
        _check_keys("scene", data, {f for f in cls.__dataclass_fields__}, required={"goal"})
        goal = _vec("goal", data["goal"], 3)
        start = Start(**_fields("start", data.get("start", {}), Start))
        houses = tuple(
            House(center=_vec(f"houses[{i}].center", h.get("center"), 2),
                  size=_vec(f"houses[{i}].size", h.get("size"), 3, positive=True))
            for i, h in enumerate(_list("houses", data.get("houses", [])))
            if _check_keys(f"houses[{i}]", h, {"center", "size"}, required={"center", "size"})
        )
        obstacles = tuple(_obstacle(i, o) for i, o in
                          enumerate(_list("obstacles", data.get("obstacles", []))))
        ceiling = _num("ceiling", data.get("ceiling", CEILING), positive=True)
        if not 0 < start.z < ceiling or not 0 < goal[2] < ceiling:
            raise ValueError("start.z and goal[2] must lie between the ground and the ceiling")
        return cls(goal=goal, start=start, houses=houses, obstacles=obstacles, ceiling=ceiling,
                   street_width=_num("street_width", data.get("street_width", 24.0), True),
                   name=str(data.get("name", "")))

    def fingerprint(self) -> str:
        """A digest of the layout (rounded to the millimetre) for equality checks."""
        canon = json.dumps(_rounded(self.to_dict()), sort_keys=True)
        return hashlib.sha256(canon.encode()).hexdigest()

    def draw_start(self, rng: np.random.Generator) -> tuple[float, float, float]:
        s = self.start
        y = s.y_mean if s.y_std == 0 else float(np.clip(rng.normal(s.y_mean, s.y_std),
                                                        -s.y_limit, s.y_limit))
        return (s.x, y, s.z)


def load_scene(path: str | Path) -> Scene:
    """Read a scene file (`.json` or `.toml`). Raises `ValueError` with the path on any error."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        data = tomllib.loads(raw.decode()) if path.suffix == ".toml" else json.loads(raw)
        if not isinstance(data, dict):
            raise ValueError("top level must be a table/object")
        return Scene.from_dict(data)
    except OSError as e:
        raise ValueError(f"cannot read scene {path}: {e.strerror}") from None
    except (ValueError, TypeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"scene {path}: {e}") from None


def check_split(split: object) -> str:
    """`split` if it is one of `SPLITS`, else `ValueError` saying which are."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, not {split!r}")
    return split  # type: ignore[return-value]


def is_hard(split: str) -> bool:
    """Whether `split` is one of the hard splits (`train-hard`, `test-hard`)."""
    return check_split(split).endswith("-hard")


def _obstacle(i: int, o: Any) -> Obstacle:
    where = f"obstacles[{i}]"
    if not isinstance(o, dict):
        raise ValueError(f"{where} must be a table/object")
    kind = o.get("kind")
    if kind not in _SHAPE:
        raise ValueError(f"{where}.kind must be one of {sorted(_SHAPE)}, not {kind!r}")
    _check_keys(where, o, _COMMON | _SHAPE[kind], required={"kind", "center"} | _SHAPE[kind])
    values = {k: _num(f"{where}.{k}", o[k], positive=k != "yaw_deg")
              for k in o if k not in ("kind", "center")}
    return Obstacle(kind=kind, center=_vec(f"{where}.center", o["center"], 2), **values)


def _check_keys(where: str, d: Any, allowed: set[str], required: set[str]) -> bool:
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a table/object")
    if extra := sorted(set(d) - allowed):
        raise ValueError(f"{where}: unknown field(s) {', '.join(extra)}")
    if missing := sorted(required - set(d)):
        raise ValueError(f"{where}: missing field(s) {', '.join(missing)}")
    return True


def _fields(where: str, d: Any, cls: type) -> dict[str, float]:
    _check_keys(where, d, set(cls.__dataclass_fields__), required=set())
    return {k: _num(f"{where}.{k}", v, positive=False) for k, v in d.items()}


def _list(where: str, v: Any) -> list:
    if not isinstance(v, list):
        raise ValueError(f"{where} must be a list")
    return v


def _num(where: str, v: Any, positive: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where} must be a finite number, not {v!r}")
    if positive and v <= 0:
        raise ValueError(f"{where} must be > 0, not {v!r}")
    return float(v)


def _vec(where: str, v: Any, n: int, positive: bool = False) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ValueError(f"{where} must be a list of {n} numbers, not {v!r}")
    return tuple(_num(f"{where}[{i}]", x, positive) for i, x in enumerate(v))


def _rounded(x: Any) -> Any:
    if isinstance(x, float):
        return round(x, 3)
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v) for v in x]
    return x
