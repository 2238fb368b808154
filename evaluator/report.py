"""The evaluation report: `report.json`, `report.md`, the paper's Fig. 3 and Fig. 4.

An evaluation is a `metrics.Evaluation`. `report.json` holds the evaluation of the
most-trained checkpoint at top level -- so the file always has the required keys
(docs/design.md §4) -- and `"evaluations"`: every evaluation of the report in flights-trained
order (the curves of Fig. 3 and 4).

A report accumulates: evaluating a checkpoint replaces its earlier evaluation and keeps the
others, as long as they were flown under the same protocol (`PROTOCOL_KEYS`); evaluations
under another protocol are dropped (with a warning), because one curve must not mix them.
Files are written to a temporary name and renamed, so a reader never sees half a report.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from common.runtime import atomic_write
from common.spec import TURN_DEG
from evaluator.metrics import (
    PROTOCOL_KEYS,
    Evaluation,
    FlightResult,
    compute_metrics,
    failures,
)

if TYPE_CHECKING:  # keep this module light: a supervisor may import it just to read reports
    from evaluator.policy import Policy
    from evaluator.protocol import FlightSettings

log = logging.getLogger("quadnav.evaluator")

REPORT_JSON, REPORT_MD = "report.json", "report.md"
FIG3, FIG4 = "fig3_collision.png", "fig4_reward_per_step.png"


def make_evaluation(policy: Policy, settings: FlightSettings, results: Sequence[FlightResult],
                    *, workers: int, elapsed_s: float) -> Evaluation:
    """The report entry of one policy's test flights."""
    return Evaluation(
        checkpoint=policy.name, flights_trained=policy.flights_trained,
        **settings.protocol(len(results)), **compute_metrics(results), **failures(results),
        weights_version=policy.weights_version, env_steps=policy.env_steps, workers=workers,
        elapsed_s=round(elapsed_s, 3),
        flights_per_s=round(len(results) / max(elapsed_s, 1e-9), 3))


def load_evaluations(out_dir: str | Path) -> list[Evaluation]:
    """The evaluations of `out_dir/report.json`; [] when there is none or it is unreadable."""
    path = Path(out_dir) / REPORT_JSON
    try:
        data = json.loads(path.read_text())
        return [Evaluation.from_dict(e) for e in data["evaluations"]]
    except FileNotFoundError:
        return []
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    log.warning("%s is unreadable; starting a new report", path)
    return []


def is_evaluated(out_dir: str | Path, checkpoint: str | Path,
                 weights_version: int | None = None) -> bool:
    """Whether `out_dir/report.json` has an evaluation of `checkpoint` (of that weights
    version, if given): how a supervisor such as `quadnav up` tells the final checkpoint is in."""
    want = str(Path(checkpoint).resolve())
    return any(e.checkpoint == want and weights_version in (None, e.weights_version)
               for e in load_evaluations(out_dir))


def merge(existing: Iterable[Evaluation], new: Evaluation) -> list[Evaluation]:
    """`existing` with `new` added (replacing the same checkpoint), in flights-trained order."""
    kept, dropped = [], 0
    for e in existing:
        if e.checkpoint == new.checkpoint:
            continue
        if e.protocol() == new.protocol():
            kept.append(e)
        else:
            dropped += 1
    if dropped:
        log.warning("dropping %d earlier evaluation(s) flown under another protocol (%s)",
                    dropped, ", ".join(PROTOCOL_KEYS))
    return sorted([*kept, new], key=lambda e: (e.flights_trained, e.checkpoint))


def write_report(out_dir: str | Path, evaluations: Sequence[Evaluation]) -> Path:
    """Write report.json, report.md and the two figures; returns report.json's path."""
    if not evaluations:
        raise ValueError("no evaluations to report")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_collision(evaluations, out / FIG3)
    plot_reward_per_step(evaluations, out / FIG4)
    atomic_write(out / REPORT_MD, markdown(evaluations))
    report = {**evaluations[-1].to_dict(), "evaluations": [e.to_dict() for e in evaluations]}
    return atomic_write(out / REPORT_JSON, json.dumps(report, indent=2) + "\n")


# --- tables ---------------------------------------------------------------------------------

_COLUMNS = ("checkpoint", "flights trained", "collision %", "success %", "timeout %",
            "reward/step ± SE", "mean steps")


def _row(e: Evaluation) -> tuple[str, ...]:
    return (e.label, str(e.flights_trained), f"{100 * e.collision_rate:.1f}",
            f"{100 * e.success_rate:.1f}", f"{100 * e.timeout_rate:.1f}",
            f"{e.reward_per_step_mean:+.3f} ± {e.reward_per_step_stderr:.3f}",
            f"{e.steps_mean:.1f}")


def markdown_table(columns: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A Markdown table's lines: the first column left-aligned, the others right-aligned."""
    return ["| " + " | ".join(columns) + " |", "|---|" + "---:|" * (len(columns) - 1),
            *("| " + " | ".join(row) + " |" for row in rows)]


def format_table(evaluations: Sequence[Evaluation]) -> str:
    """The table printed at the end of a run (aligned plain text)."""
    rows = [_COLUMNS, *(_row(e) for e in evaluations)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(_COLUMNS))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                       for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _protocol_line(e: Evaluation) -> str:
    where = f"scene {e.scene}" if e.scene else f"the {e.split} split"
    sensor = (f", depth noise {e.depth_noise:g}, dropout {e.dropout:g}"
              if e.depth_noise or e.dropout else "")
    climb = f", navigator climb {e.navigator_climb:g} m/s" if e.navigator_climb else ""
    turns = f", turns {e.turn_deg:g}°" if e.turn_deg != TURN_DEG else ""
    return (f"{e.flights} flights per checkpoint on {where}, ε = {e.epsilon:g}, "
            f"seed {e.seed}, camera {e.camera}{sensor}, step limit {e.max_steps}{climb}{turns}")


def markdown(evaluations: Sequence[Evaluation]) -> str:
    """report.md: the protocol, the table and the figures."""
    lines = ["# quadnav evaluation", "",
             f"Test-flight protocol (paper §IV): {_protocol_line(evaluations[-1])}. "
             "A flight ends at the goal, at a collision or at the step limit; reward per step "
             "is each flight's total reward over its steps, averaged over flights, ± its "
             "standard error.", "",
             *markdown_table(_COLUMNS, (_row(e) for e in evaluations))]
    if any(e.collision_by_hit or e.timeout_height_m is not None for e in evaluations):
        lines += ["", "Why flights failed: the share of the flights that collided with each "
                  "kind of thing, and how high above the goal the timed-out flights ended "
                  "(the goal is reached within 2 m).", "",
                  *markdown_table(("checkpoint", "collisions by what was hit",
                                   "timeouts: mean height above the goal"),
                                  (_failure_row(e) for e in evaluations))]
    lines += ["", f"![collision % vs training flights (paper Fig. 3)]({FIG3})", "",
              f"![reward per step ± SE vs training flights (paper Fig. 4)]({FIG4})", ""]
    return "\n".join(lines)


def _failure_row(e: Evaluation) -> tuple[str, str, str]:
    hits = ", ".join(f"{kind} {100 * share:.1f} %" for kind, share in e.collision_by_hit.items())
    height = "–" if e.timeout_height_m is None else f"{e.timeout_height_m:+.1f} m"
    return e.label, hits or "–", height


# --- figures (matplotlib, Agg: no display needed) ----------------------------------------------

def _axes(title: str, ylabel: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.set(title=title, xlabel="training flights", ylabel=ylabel)
    ax.grid(True, alpha=0.3)
    return plt, fig, ax


def _finish(plt, fig, ax, evaluations: Sequence[Evaluation], path: Path) -> None:
    xs = sorted({e.flights_trained for e in evaluations})
    if len(xs) <= 12:
        ax.set_xticks(xs)
    if all(e.is_baseline for e in evaluations):
        ax.set_xticks(xs, [" / ".join(e.checkpoint for e in evaluations)])
    lo, hi = xs[0], xs[-1]
    pad = max((hi - lo) * 0.08, 0.5 if hi == lo else 0)
    ax.set_xlim(lo - pad, hi + pad)
    fig.text(0.99, 0.01, _protocol_line(evaluations[-1]), ha="right", va="bottom",
             fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_collision(evaluations: Sequence[Evaluation], path: Path) -> None:
    """Collision % per checkpoint vs training flights (paper Fig. 3)."""
    plt, fig, ax = _axes("Collision percentage in test flights (paper Fig. 3)", "collision %")
    xs = [e.flights_trained for e in evaluations]
    ys = [100 * e.collision_rate for e in evaluations]
    ax.plot(xs, ys, "o-", color="tab:red")
    for x, y in zip(xs, ys, strict=True):
        ax.annotate(f"{y:.0f}%", (x, y), textcoords="offset points", xytext=(0, 7),
                    ha="center", fontsize=8)
    ax.set_ylim(0, 108)
    _finish(plt, fig, ax, evaluations, path)


def plot_reward_per_step(evaluations: Sequence[Evaluation], path: Path) -> None:
    """Average reward per step ± standard error vs training flights (paper Fig. 4)."""
    plt, fig, ax = _axes("Average reward per step in test flights (paper Fig. 4)",
                         "reward per step (mean ± SE)")
    xs = [e.flights_trained for e in evaluations]
    ys = [e.reward_per_step_mean for e in evaluations]
    se = [e.reward_per_step_stderr for e in evaluations]
    ax.errorbar(xs, ys, yerr=se, fmt="o-", color="tab:blue", ecolor="0.3", capsize=4)
    for x, y, e in zip(xs, ys, se, strict=True):
        ax.annotate(f"{y:+.2f}", (x, y + e), textcoords="offset points", xytext=(0, 6),
                    ha="center", fontsize=8)
    if min(y - e for y, e in zip(ys, se, strict=True)) < 0 < max(
            y + e for y, e in zip(ys, se, strict=True)):
        ax.axhline(0.0, color="0.5", linewidth=0.8)  # only where it does not squash the data
    ax.margins(y=0.15)
    _finish(plt, fig, ax, evaluations, path)
