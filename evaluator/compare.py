"""Several runs' evaluations side by side: one table and the paper's two figures, overlaid.

    python -m evaluator.compare --run paper=runs/paper/eval --run improved=runs/improved/eval \\
        --baseline navigator=eval/baseline-navigator --baseline untrained=eval/baseline-untrained \\
        --out docs/figures

Each `--run LABEL=DIR` is an evaluator output directory (its `report.json`), or a `quadnav
sweep` directory, whose seeds' evaluations on `--split` (OUT/seed-N/eval-SPLIT) are its runs;
several `--run` with the same label are training runs of one configuration (seeds): the
table and the figures then show their mean and its 95 % bootstrap interval over the runs, as
a band (`evaluator.intervals`); a figure draws only the checkpoints every run of a label has
(a run's extra final checkpoint, a flight past the others', is in the table alone).
`--baseline LABEL=DIR` adds a horizontal line. With several labels, a second table gives
each label's mean collision and success rates minus the first label's, with the 95 %
bootstrap interval of the difference (each label's runs resampled apart). With `--paired`,
the i-th run of every label is the same training run (e.g. one seed's final checkpoint and
an ensemble of its last few, `evaluator --ensemble`): the difference is then the mean of the
per-run differences, pairs resampled together, so the spread between runs cancels.
With `--tested`, a sweep directory's runs are the checkpoints its sweep tested, one point
each: every seed its `sweep.json` names, with the checkpoint `--select` chose for it (or its
final one), at its run's training flights; `--run LABEL=DIR/sweep-ensembleK.json` takes the
ensembles a `sweep --ensemble K` tested instead. Sweeps of one flight budget then compare whichever
checkpoint each seed's rule picked.
Only evaluations with the same protocol (flights, split or scene, seed, ε) are compared; a
mismatch is an error, not a silent mix. Writes `compare_collision.png` and
`compare_reward_per_step.png` to `--out`, and, where a label has several runs,
`compare_runs.png`: each run's collision and success rates as a dot, at the last checkpoint
every run of its label has, beside the mean and its interval (how far apart the seeds end).
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

from common.cli import Parser, run_main
from common.sim.scene import SPLITS
from common.spec import POLICY_ENV_KEYS
from evaluator.intervals import bootstrap, bootstrap_difference, bootstrap_paired_difference
from evaluator.metrics import METRIC_KEYS, PROTOCOL_KEYS, Evaluation
from evaluator.report import load_evaluations, markdown_table

COMPARED = tuple(k for k in PROTOCOL_KEYS if k not in POLICY_ENV_KEYS)
"""The report's protocol, less what each checkpoint flies with from its own training."""
Series = dict[str, list[list[Evaluation]]]
"""label -> one list of evaluations (by training flights) per run."""
COLORS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown",
          "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def _labelled(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"want LABEL=DIR, got {text!r}")
    return label, Path(path)


def seed_dir(sweep: Path, seed: int) -> Path:
    """Where a `quadnav sweep` directory keeps seed `seed`'s run: SWEEP/seed-N."""
    return sweep / f"seed-{seed}"


def eval_dir(sweep: Path, seed: int, split: str) -> Path:
    """Where it keeps that seed's test flights on `split`: SWEEP/seed-N/eval-SPLIT."""
    return seed_dir(sweep, seed) / f"eval-{split}"


def tested_name(record: dict[str, Any]) -> str:
    """The file name of the checkpoint a sweep's seed record tested: the one its selection
    chose (`tested`), else its last."""
    return Path(record.get("tested", record["checkpoint"])).name


def run_dirs(path: Path, split: str = "test") -> list[Path]:
    """The evaluator output directories `path` stands for: itself, or, for a sweep's
    directory, each seed's evaluation on `split` (in seed order)."""
    if (path / "report.json").is_file():
        return [path]
    seeds = sorted(int(d.name[5:]) for d in path.glob("seed-*") if d.name[5:].isdigit())
    return [d for s in seeds if (d := eval_dir(path, s, split)).is_dir()] or [path]


def tested_runs(sweep: Path, split: str = "test") -> list[list[Evaluation]]:
    """A sweep directory's tested checkpoints on `split`, one run of one evaluation per seed
    of its `sweep.json` (or of the summary file `sweep` names, e.g. `sweep-ensemble4.json`),
    each at its run's training flights (`--tested`)."""
    summary = sweep if sweep.is_file() else sweep / "sweep.json"
    sweep = summary.parent
    try:
        records = json.loads(summary.read_text())["seeds"]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{summary}: not a finished sweep's summary ({e})") from None
    runs = []
    for record in records:
        name, out = tested_name(record), eval_dir(sweep, record["seed"], split)
        flown = [e for e in load_evaluations(out) if Path(e.checkpoint).name == name]
        if not flown:
            raise ValueError(f"{out}: no evaluation of {name}, the checkpoint the sweep tested")
        runs.append([dataclasses.replace(flown[0], flights_trained=int(record["flights"]))])
    return runs


def load_series(pairs: list[tuple[str, Path]], split: str = "test",
                tested: bool = False) -> Series:
    """label -> one list of evaluations (by training flights) per run directory given; with
    `tested`, each sweep's tested checkpoints (`tested_runs`)."""
    series: Series = defaultdict(list)
    for label, given in pairs:
        if tested:
            series[label] += tested_runs(given, split)
            continue
        for path in run_dirs(given, split):
            evaluations = load_evaluations(path)
            if not evaluations:
                raise ValueError(f"{path}: no report.json with evaluations")
            series[label].append(sorted(evaluations, key=lambda e: e.flights_trained))
    return dict(series)


def check_protocol(*groups: Series) -> dict[str, Any]:
    """The shared protocol of every evaluation, or `ValueError` naming the odd one out."""
    seen: dict[str, Any] | None = None
    for group in groups:
        for label, runs in group.items():
            for run in runs:
                for e in run:
                    protocol = {k: getattr(e, k) for k in COMPARED}
                    if seen is None:
                        seen = protocol
                    elif protocol != seen:
                        raise ValueError(f"{label} ({e.checkpoint}): protocol {protocol} "
                                         f"differs from {seen}")
    if seen is None:
        raise ValueError("nothing to compare")
    return seen


def by_flights(runs: list[list[Evaluation]], key: str,
               complete: bool = False) -> dict[int, list[float]]:
    """training flights -> the value of `key` in each run that has that checkpoint; with
    `complete`, only the training flights every run has a checkpoint of."""
    out: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        for e in run:
            out[e.flights_trained].append(float(getattr(e, key)))
    return {f: v for f, v in sorted(out.items()) if not complete or len(v) == len(runs)}


def last_common(runs: list[list[Evaluation]], key: str) -> tuple[int, list[float]]:
    """The last training-flights point every run has, and each run's value of `key` there
    (`ValueError` when the runs share none)."""
    common = by_flights(runs, key, complete=True)
    if not common:
        raise ValueError("the runs have no checkpoint in common")
    flights = max(common)
    return flights, common[flights]


COLUMNS = ("configuration", "flights trained", "runs", "collision %", "success %",
           "timeout %", "reward/step ± SE", "mean steps")


def comparison_table(series: Series, baselines: Series) -> str:
    """Rows per (label, training flights): the mean over runs, and its 95 % bootstrap
    interval when there are several."""
    rows = []

    def cell(values: list[float], scale: float = 100.0, fmt: str = ".1f") -> str:
        return bootstrap(values).format(scale, fmt)

    for group in (baselines, series):
        for label, runs in group.items():
            columns = {k: by_flights(runs, k) for k in METRIC_KEYS}
            for flights in columns["collision_rate"]:
                c = {k: columns[k][flights] for k in METRIC_KEYS}
                se = statistics.fmean(c["reward_per_step_stderr"])
                reward = f"{cell(c['reward_per_step_mean'], 1.0, '+.3f')} ± {se:.3f}"
                rows.append((label, str(flights), str(len(c["collision_rate"])),
                             cell(c["collision_rate"]), cell(c["success_rate"]),
                             cell(c["timeout_rate"]), reward,
                             f"{statistics.fmean(c['steps_mean']):.1f}"))
    return "\n".join(markdown_table(COLUMNS, rows))


def difference_table(series: Series, paired: bool = False) -> str:
    """Each label after the first, minus the first: the difference of the mean collision and
    success rates over runs, at each training-flights point both have every run of; with
    `paired`, the i-th runs of the two labels are one training run (`ValueError` unless the
    labels have as many runs)."""
    keys = ("collision_rate", "success_rate")
    (first, reference), *others = series.items()
    theirs = {k: by_flights(reference, k, complete=True) for k in keys}
    difference = bootstrap_paired_difference if paired else bootstrap_difference
    rows = []
    for label, runs in others:
        if paired and len(runs) != len(reference):
            raise ValueError(f"--paired: {label} has {len(runs)} runs, {first} "
                             f"{len(reference)}; the i-th runs must be one training run")
        ours = {k: by_flights(runs, k, complete=True) for k in keys}
        rows += [(f"{label} − {first}", str(flights),
                  *(difference(ours[k][flights], theirs[k][flights]).format(
                      100.0, "+.1f") for k in keys))
                 for flights in ours[keys[0]] if flights in theirs[keys[0]]]
    return "\n".join(markdown_table(("difference", "flights trained", "collision points",
                                      "success points"), rows))


def plot(series: Series, baselines: Series, protocol: dict[str, Any],
         out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    note = (f"{protocol['flights']} test flights per point, {protocol['split']} split, "
            f"seed {protocol['seed']}, ε = {protocol['epsilon']:g}; "
            "bands: 95 % bootstrap interval of the mean over runs")
    for key, name, ylabel, scale in (
            ("collision_rate", "compare_collision.png", "collision % (paper Fig. 3)", 100.0),
            ("reward_per_step_mean", "compare_reward_per_step.png",
             "reward per step (paper Fig. 4)", 1.0)):
        fig, ax = plt.subplots(figsize=(7.0, 4.4))
        for (label, runs), color in zip(series.items(), itertools.cycle(COLORS)):
            values = by_flights(runs, key, complete=True)  # a band of all the runs
            xs = list(values)
            means = [statistics.fmean(v) * scale for v in values.values()]
            ax.plot(xs, means, "o-", color=color, label=f"{label} ({len(runs)} run"
                    f"{'s' if len(runs) > 1 else ''})")
            if len(runs) > 1:
                bands = [bootstrap(v) for v in values.values()]
                ax.fill_between(xs, [b.low * scale for b in bands],
                                [b.high * scale for b in bands], color=color, alpha=0.15)
            if key == "reward_per_step_mean" and len(runs) == 1:
                se = [e.reward_per_step_stderr for e in runs[0]]
                ax.errorbar(xs, means, yerr=se, fmt="none", ecolor=color, capsize=3)
        for (label, runs), style in zip(baselines.items(), ("--", ":", "-."), strict=False):
            value = statistics.fmean(float(getattr(run[0], key)) for run in runs) * scale
            ax.axhline(value, color="0.35", linestyle=style, linewidth=1.2,
                       label=f"{label} ({value:.0f}%)" if scale == 100 else
                       f"{label} ({value:+.2f})")
        ax.set(xlabel="training flights", ylabel=ylabel)
        if scale == 100:
            ax.set_ylim(0, 105)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.text(0.99, 0.01, note, ha="right", va="bottom", fontsize=7, color="0.4")
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        path = out / name
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    if any(len(runs) > 1 for runs in series.values()):
        written.append(_plot_runs(plt, series, protocol, out / "compare_runs.png"))
    return written


def _plot_runs(plt: Any, series: Series, protocol: dict[str, Any], path: Path) -> Path:
    """Each label's runs as dots at their last common checkpoint, with the mean and its 95 %
    bootstrap interval: one panel for the collision rate, one for the success rate."""
    fig, axes = plt.subplots(1, 2, figsize=(2 * max(3.5, 1.0 + 0.9 * len(series)), 4.4))
    names = []
    for x, ((label, runs), color) in enumerate(zip(series.items(), itertools.cycle(COLORS))):
        for ax, key in zip(axes, ("collision_rate", "success_rate"), strict=True):
            try:
                flights, values = last_common(runs, key)
            except ValueError as e:
                raise ValueError(f"{label}: {e}") from None
            # the dots spread sideways by their rank, so that equal values stay apart
            order = sorted(range(len(values)), key=values.__getitem__)
            offsets = [0.0] * len(values)
            for rank, i in enumerate(order):
                offsets[i] = 0.25 * (rank / max(len(values) - 1, 1) - 0.5)
            ax.scatter([x + o for o in offsets], [v * 100 for v in values], s=18, color=color,
                       alpha=0.8, zorder=3)
            mean = bootstrap(values)
            ax.errorbar([x + 0.32], [mean.value * 100],
                        yerr=[[(mean.value - mean.low) * 100], [(mean.high - mean.value) * 100]],
                        fmt="s", color="0.2", capsize=4, markersize=5, zorder=4)
        names.append(f"{label}\n{len(runs)} run{'s' if len(runs) > 1 else ''}\n"
                     f"{flights} flights")
    for ax, ylabel in zip(axes, ("collision %", "success %"), strict=True):
        ax.set_xticks(range(len(names)), names, fontsize=7)
        ax.set(ylabel=ylabel, ylim=(-3, 103))
        ax.grid(True, axis="y", alpha=0.3)
    note = (f"each dot a run on {protocol['flights']} flights of the {protocol['split']} split; "
            "squares: the mean over runs and its 95 % bootstrap interval")
    fig.text(0.99, 0.01, note, ha="right", va="bottom", fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m evaluator.compare", description=__doc__)
    parser.add_argument("--run", type=_labelled, action="append", default=[], required=True,
                        metavar="LABEL=DIR", help="an evaluator output directory (repeatable)")
    parser.add_argument("--baseline", type=_labelled, action="append", default=[],
                        metavar="LABEL=DIR", help="a baseline's output directory (repeatable)")
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="a sweep directory's evaluations on this split (default test)")
    parser.add_argument("--tested", action="store_true",
                        help="each --run is a sweep directory: compare the checkpoint its "
                             "sweep tested for each seed (chosen by --select, or the final "
                             "one), at the run's training flights")
    parser.add_argument("--paired", action="store_true",
                        help="the i-th run of every label is the same training run (given "
                             "in the same order): differences are of paired runs")
    parser.add_argument("--out", type=Path, default=Path("."), help="where the PNGs go")
    args = parser.parse_args(argv)
    try:
        series = load_series(args.run, args.split, args.tested)
        baselines = load_series(args.baseline, args.split)
        protocol = check_protocol(series, baselines)
    except (OSError, ValueError) as e:
        print(f"compare: error: {e}", file=sys.stderr)
        return 2
    try:
        differences = difference_table(series, args.paired) if len(series) > 1 else ""
    except ValueError as e:
        print(f"compare: error: {e}", file=sys.stderr)
        return 2
    print(comparison_table(series, baselines))
    if differences:
        print()
        print(differences)
    try:
        written = plot(series, baselines, protocol, args.out)
    except (OSError, ValueError) as e:
        print(f"compare: error: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    run_main("compare", main)
