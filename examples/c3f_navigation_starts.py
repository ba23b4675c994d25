"""Where the coordination-graph arms of Table I start fine-tuning, read from a run of
``examples/c3f_navigation.py`` (it trains nothing).

The navigation twin of ``c3f_skirmish_starts.py``: for each sequence and seed of the flags given
(the same flags as the ``c3f_navigation.py`` run, so that it finds that run's directory), this
prints and writes ``<outdir>/starts.md``, a row per network C3F or DCG-transfer starts from or
passes through (:mod:`c3f.meta.starts` says which): its distance from its own init and, for the
meta policy, from the mean of C3F's runs; its TD losses on 64 episodes of each meta-training
task's replay, targeted at itself and at that task's own run; and its greedy normalised score
(0 = stop, 1 = scripted, as in the recipe's table) on the recipe's evaluation worlds of every task
of the sequence. ``--outer-rates``, ``--outer-targets`` and ``--outer-steps`` add the meta
policies of other meta-updates of the same runs, for choosing one on the meta-training tasks.

    python examples/c3f_navigation_starts.py --outer-rates 0.002,0.01 --outer-targets sub-task \\
        --outer-steps 10 --paper --sequences 1 --seeds 0 --methods C3F --outdir runs/nav
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import c3f_navigation as recipe  # noqa: E402  (the sibling recipe whose runs this reads)

from c3f.console import quiet_third_party_logs  # noqa: E402
from c3f.envs.navigation.policies import reference_returns  # noqa: E402
from c3f.evaluation import normalised_score  # noqa: E402
from c3f.meta import MetaLearner  # noqa: E402
from c3f.meta.starts import Evaluate, starts_main  # noqa: E402


def scores(cfg: recipe.Config, learner: MetaLearner) -> Evaluate:
    """A network's cell on a task: its greedy return on the learner's evaluation worlds, normalised
    by the stop and scripted policies' returns on the same worlds (as the recipe normalises)."""
    references: dict[str, tuple[float, float]] = {}

    def cell(params, task) -> str:
        if task.name not in references:
            refs = [reference_returns(task, episodes=1, seed=e) for e in learner.eval_seeds]
            references[task.name] = tuple(float(np.mean([r[k] for r in refs])) for k in ("stop", "scripted"))
        score = normalised_score(float(np.mean(learner.evaluate(params, task))), *references[task.name])
        return f"{float(score):.2f}"

    return cell


def caption(cfg: recipe.Config) -> str:
    return (
        "Greedy normalised score (0 stop, 1 scripted) on each task; distances are L2 over all "
        f"parameters ({cfg.eval_episodes} evaluation episodes per cell; run folder {recipe.run_dir(cfg)})."
    )


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    starts_main(recipe, scores, caption, argv)


if __name__ == "__main__":
    main(sys.argv[1:])
