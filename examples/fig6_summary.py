"""Fig. 6 across settings: one markdown table from the skirmish recipe's ``fig6.csv`` files.

``examples/c3f_skirmish.py`` writes one ``fig6.csv`` per run folder (a row per method, seed and
greedy evaluation: ``sequence,method,seed,episode,frames,win,ally_hp_loss,return``), and a study
done in parts leaves several (one per setting, or per method added later). This reads them all
and writes, per setting and method, over seeds (mean [95 % percentile-bootstrap CI],
``c3f.evaluation.bootstrap_ci``):

- the win rate at the last evaluation, and the allied hit points lost there;
- the mean win rate over the evaluations after the untrained one (episode 0): a run's whole
  fine-tuning, which one evaluation alone can misrepresent (a policy that avoids the fight at the
  end of a run that won before);

and, per setting, ``--method`` (C3F) minus ``--baseline`` (DCG, the transfer baseline) in that
mean, seed by seed (the two arms of a seed share the setting and seed), with the number of seeds
where the method is ahead. Files may repeat rows (a read-back folder holds the rows of an earlier
one): equal rows count once, rows that disagree are refused, naming both files.

Usage::

    python examples/fig6_summary.py docs/skirmish/fig6_*_4x8/fig6.csv --out summary.md
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from c3f.evaluation import bootstrap_ci, interval_text

#: (sequence, method, seed) -> {episode: (win, ally_hp_loss)}
Curves = dict[tuple[str, str, int], dict[int, tuple[float, float]]]
COLUMNS = ("sequence", "method", "seed", "episode", "win", "ally_hp_loss")


def read_curves(paths: Sequence[Path]) -> Curves:
    """The evaluations of every run in ``paths``; equal repeated rows count once.

    Raises:
        ValueError: a file without the recipe's columns, a value that is not a number, or two
            rows of one run and episode that disagree (naming both files).
    """
    curves: Curves = {}
    seen_in: dict[tuple[str, str, int, int], Path] = {}
    for path in paths:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(
                    f"{path} has no column(s) {missing}; expected a fig6.csv of examples/c3f_skirmish.py"
                )
            for line, row in enumerate(reader, start=2):
                try:
                    run = (row["sequence"], row["method"], int(row["seed"]))
                    episode = int(float(row["episode"]))
                    value = (float(row["win"]), float(row["ally_hp_loss"]))
                except ValueError as error:
                    raise ValueError(
                        f"{path}:{line}: {error}; expected numbers in seed, episode, win, ally_hp_loss"
                    ) from None
                if not all(math.isfinite(v) for v in value):
                    raise ValueError(f"{path}:{line}: win/ally_hp_loss {value}; expected finite numbers")
                known = curves.setdefault(run, {}).get(episode)
                if known is not None and known != value:
                    raise ValueError(
                        f"{run[1]} seed {run[2]} on {run[0]} at episode {episode}: {known} in "
                        f"{seen_in[(*run, episode)]} but {value} in {path}; expected one result per run"
                    )
                curves[run][episode] = value
                seen_in.setdefault((*run, episode), path)
    return curves


def run_statistics(curve: dict[int, tuple[float, float]]) -> dict[str, float]:
    """A run's final win and allied loss, and its mean win after episode 0."""
    episodes = sorted(curve)
    after = [curve[e][0] for e in episodes if e > 0]
    if not after:
        raise ValueError(f"a run with evaluations at {episodes} only; expected some after episode 0")
    return {
        "final_win": curve[episodes[-1]][0],
        "final_loss": curve[episodes[-1]][1],
        "mean_win": sum(after) / len(after),
        "last_episode": episodes[-1],
    }


def _ci(values: list[float]) -> str:
    return interval_text(*bootstrap_ci(values))


def summary_table(curves: Curves, method: str = "C3F", baseline: str = "DCG") -> str:
    """The markdown of the two tables (see the module's docstring)."""
    stats = {run: run_statistics(curve) for run, curve in curves.items()}
    settings = sorted({run[0] for run in stats})
    lines = [
        "| setting | method | seeds | final win | mean win after 0 | allied HP lost (final) |",
        "|---|---|---|---|---|---|",
    ]
    for setting in settings:
        for name in sorted({run[1] for run in stats if run[0] == setting}):
            runs = sorted((run for run in stats if run[:2] == (setting, name)), key=lambda r: r[2])
            last = {stats[r]["last_episode"] for r in runs}
            if len(last) > 1:
                raise ValueError(
                    f"{name} on {setting}: seeds end at episodes {sorted(last)}; expected one budget"
                )
            lines.append(
                f"| {setting} | {name} | {','.join(str(r[2]) for r in runs)} "
                f"| {_ci([stats[r]['final_win'] for r in runs])} | {_ci([stats[r]['mean_win'] for r in runs])} "
                f"| {_ci([stats[r]['final_loss'] for r in runs])} |"
            )
    lines += [
        "",
        f"{method} minus {baseline}, mean win after 0, over the seeds both ran:",
        "",
        f"| setting | seeds | {method} - {baseline} | seeds {method} ahead |",
        "|---|---|---|---|",
    ]
    for setting in settings:
        seeds = sorted(s for (q, m, s) in stats if q == setting and m == method and (q, baseline, s) in stats)
        if not seeds:
            continue
        diffs = [
            stats[(setting, method, s)]["mean_win"] - stats[(setting, baseline, s)]["mean_win"] for s in seeds
        ]
        ahead = sum(d > 0 for d in diffs)
        lines.append(f"| {setting} | {','.join(map(str, seeds))} | {_ci(diffs)} | {ahead} of {len(seeds)} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("csv", nargs="+", type=Path, help="fig6.csv files of examples/c3f_skirmish.py")
    parser.add_argument("--method", default="C3F", help="the method compared (default C3F)")
    parser.add_argument(
        "--baseline", default="DCG", help="what it is compared with (default DCG, the transfer baseline)"
    )
    parser.add_argument("--out", type=Path, help="write the markdown here (default: standard output)")
    args = parser.parse_args(argv)
    missing = [str(p) for p in args.csv if not p.is_file()]
    if missing:
        parser.error(f"csv {missing}: no such file(s); expected fig6.csv files")
    try:
        table = summary_table(read_curves(args.csv), args.method, args.baseline)
    except ValueError as error:
        parser.error(str(error))
    if args.out is None:
        sys.stdout.write(table)
    else:
        args.out.write_text(table)


if __name__ == "__main__":
    main()
