"""Where the coordination-graph arms of Fig. 6 start fine-tuning, read from a run of
``examples/c3f_skirmish.py`` (it trains nothing).

C3F fine-tunes its meta policy (the mean of its meta-training runs, then the MAML steps), DCG
by sequential transfer fine-tunes the network trained on the meta-training settings in turn.
Whether C3F can help depends on those starts. For each sequence and seed of the flags given
(the same flags as the ``c3f_skirmish.py`` run, so that it finds that run's directory), this
prints and writes ``<outdir>/starts.md``, a row per network (:mod:`c3f.meta.starts` says which):
its distance from its own init and, for the meta policy, from the mean of C3F's runs; its TD
losses on 64 battles of each meta-training setting's replay, targeted at itself and at that
setting's own run; and its greedy win rate / allied health lost on the ``--eval-battles`` fixed
battles of each meta-training setting and of the held-out one. With ``--outer-rates 0.1,1`` (a
flag of this script), a row per outer rate ``beta_u``: the meta policy the same runs give with that
rate (``beta_p`` in the run's ratio to ``beta_u``), ``--outer-steps`` steps of ``--outer-targets``
targets (defaults: the run's ``--meta-updates`` and ``--meta-targets``), for choosing the
meta-update on the meta-training settings rather than on the held-out one.

    python examples/c3f_skirmish_starts.py --seeds 0,1,2 --meta-train-episodes 400 \\
        --meta-test-episodes 1600 --eval-every 200 --eval-battles 32 --hidden-size 64 \\
        --batch-episodes 8 --updates-per-episode 4 --meta-batch-episodes 16 \\
        --eps-anneal-steps 20000 --no-anchor --outdir runs/fig6_4x8
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import c3f_skirmish as recipe  # noqa: E402  (the sibling recipe whose runs this reads)

from c3f.console import quiet_third_party_logs  # noqa: E402
from c3f.meta.starts import ALGORITHM, Evaluate, starts_main  # noqa: E402


def battles(cfg: recipe.Config, learner) -> Evaluate:
    """A network's cell on a setting: greedy win rate / allied health lost on the recipe's fixed battles."""
    algorithm = recipe.make_method_algorithm(cfg, ALGORITHM)

    def cell(params, task) -> str:
        m = recipe.evaluate_params(cfg, algorithm, params, task)
        return f"{m['win']:.2f} / {m['ally_hp_loss']:.2f}"

    return cell


def caption(cfg: recipe.Config) -> str:
    return (
        "Greedy win rate / allied health lost on the fixed battles of each setting; distances are L2 "
        f"over all parameters ({cfg.eval_battles} battles per cell; run folder {recipe.run_dir(cfg)})."
    )


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    starts_main(recipe, battles, caption, argv)


if __name__ == "__main__":
    main(sys.argv[1:])
