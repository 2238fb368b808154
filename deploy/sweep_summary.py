"""A sweep's summary (`quadnav sweep`, deploy/sweep.py): each seed's record and rates, each
rate's mean and interquartile mean over the seeds with their 95 % bootstrap intervals
(`evaluator.intervals`), the median seed by the rule fixed before the runs, the curves over
training, and all of it as Markdown; `summary_name` is its files' name."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from evaluator import compare
from evaluator.intervals import bootstrap, median_index
from evaluator.metrics import Evaluation
from evaluator.report import markdown_table

if TYPE_CHECKING:
    from deploy.sweep import SweepSpec

RATES = ("collision_rate", "success_rate", "timeout_rate")


def summarise(spec: SweepSpec, records: list[dict[str, Any]],
              evaluations: dict[str, list[Evaluation]],
              curves: list[list[Evaluation]] | None = None) -> dict[str, Any]:
    """The sweep's figures: per seed, and over seeds (mean [95 % CI], IQM [95 % CI]); with
    `curves`, over seeds at each checkpoint every seed has."""
    first = spec.splits[0]
    median = median_index([e.collision_rate for e in evaluations[first]])
    over: dict[str, Any] = {}
    for split, runs in evaluations.items():
        over[split] = {}
        for key in (*RATES, "reward_per_step_mean"):
            values = [float(getattr(e, key)) for e in runs]
            mean, middle = bootstrap(values), bootstrap(values, "iqm")
            over[split][key] = {"mean": mean.value, "ci95": [mean.low, mean.high],
                                "iqm": middle.value, "iqm_ci95": [middle.low, middle.high]}
    return {
        "preset": spec.preset, "config": str(spec.config) if spec.config else None,
        "flights": spec.flights, "splits": list(spec.splits), "precision": spec.precision,
        "config_fields": spec.cfg.to_dict(),
        "seeds": [{**r, **{split: {k: getattr(evaluations[split][i], k)
                                   for k in (*RATES, "reward_per_step_mean")}
                           for split in spec.splits}}
                  for i, r in enumerate(records)],
        "over_seeds": over,
        "median_seed": records[median]["seed"],
        "median_rule": f"median collision rate on the {first} split",
        "selection": _selection(spec),
        **({"curves": _curve_figures(first, curves)} if curves else {}),
    }


def _selection(spec: SweepSpec) -> str:
    """Which of a seed's checkpoints is tested, in words."""
    if spec.select:
        return (f"the most successes in {spec.select} validation flights on "
                f"{_splits(spec.select_splits)}")
    if spec.ensemble > 1:
        return f"the final checkpoint with the {spec.ensemble - 1} before it, as one network"
    return "the final checkpoint"


def _splits(splits: tuple[str, ...]) -> str:
    names = " and ".join(splits)
    return f"the {names} split" + ("s each" if len(splits) > 1 else "")


def _curve_figures(split: str, curves: list[list[Evaluation]]) -> dict[str, Any]:
    points: dict[int, dict[str, Any]] = {}
    for key in (*RATES, "reward_per_step_mean"):
        for flights, values in compare.by_flights(curves, key, complete=True).items():
            mean = bootstrap(values)
            points.setdefault(flights, {"flights_trained": flights, "runs": len(values)})[
                key] = {"mean": mean.value, "ci95": [mean.low, mean.high]}
    return {"split": split, "points": list(points.values())}


def markdown(summary: dict[str, Any]) -> str:
    """The sweep as Markdown: the seeds, then the figures over seeds."""
    splits = summary["splits"]
    lines = [f"# Sweep: preset {summary['preset']}"
             + (f" + {summary['config']}" if summary["config"] else ""),
             "",
             f"{len(summary['seeds'])} seed{'s' if len(summary['seeds']) > 1 else ''}; "
             f"each seed's checkpoint ({summary['selection']}) tested on "
             f"{summary['flights']} flights of each split. Median seed "
             f"({summary['median_rule']}): **{summary['median_seed']}**.", ""]
    columns = ("seed", "training", "flights", "tested", "env steps", "updates",
               *(f"{s} collision %" for s in splits), *(f"{s} success %" for s in splits))
    rows = []
    for r in summary["seeds"]:
        minutes, seconds = divmod(round(r["train_s"]), 60)
        rows.append((str(r["seed"]), f"{minutes} min {seconds:02d} s", str(r["flights"]),
                     compare.tested_name(r),
                     f"{r['env_steps']:,}", f"{r['updates']:,}",
                     *(f"{r[s]['collision_rate'] * 100:.1f}" for s in splits),
                     *(f"{r[s]['success_rate'] * 100:.1f}" for s in splits)))
    lines += markdown_table(columns, rows)
    lines += ["", "Over seeds: mean [95 % bootstrap interval]; IQM [95 % bootstrap interval].",
              ""]
    rows = []
    for split in splits:
        for key in (*RATES, "reward_per_step_mean"):
            f = summary["over_seeds"][split][key]
            scale, fmt = (1.0, "+.3f") if key == "reward_per_step_mean" else (100.0, ".1f")
            rows.append((split, key.replace("_rate", " %").replace("_", " "),
                         f"{f['mean'] * scale:{fmt}} [{f['ci95'][0] * scale:{fmt}}, "
                         f"{f['ci95'][1] * scale:{fmt}}]",
                         f"{f['iqm'] * scale:{fmt}} [{f['iqm_ci95'][0] * scale:{fmt}}, "
                         f"{f['iqm_ci95'][1] * scale:{fmt}}]"))
    lines += markdown_table(("split", "figure", "mean [95 % CI]", "IQM [95 % CI]"), rows)
    if "curves" in summary:
        curves = summary["curves"]
        lines += ["", f"Over training, on the {curves['split']} split: mean [95 % bootstrap "
                  "interval] over the seeds (compare_collision.png, compare_reward_per_step.png).",
                  ""]
        rows = [(str(c["flights_trained"]), str(c["runs"]),
                 *(f"{c[k]['mean'] * 100:.1f} [{c[k]['ci95'][0] * 100:.1f}, "
                   f"{c[k]['ci95'][1] * 100:.1f}]" for k in RATES[:2]),
                 f"{c['reward_per_step_mean']['mean']:+.3f}") for c in curves["points"]]
        lines += markdown_table(("training flights", "seeds", "collision %", "success %",
                                 "reward/step"), rows)
    return "\n".join(lines) + "\n"


def summary_name(spec: SweepSpec) -> str:
    """`sweep`, or `sweep-ensembleK` for `--ensemble K`: a directory's sweeps of its final
    checkpoints and of their ensembles keep their summaries side by side."""
    return "sweep" if spec.ensemble == 1 else f"sweep-ensemble{spec.ensemble}"
