"""Fig. 6 of the paper: C3F against QMIX, DCG, DICG and RODE on the skirmish battles' held-out settings.

The paper's StarCraft II experiment: three task groups (Symmetric, Asymmetric I, Asymmetric II) of
three settings each; each setting is in turn the meta-testing task and the other two of its group
the meta-training tasks, so there are nine sequences ``"<group>:<held-out setting>"``
(``c3f.envs.task_sequence("skirmish", key)``, ``--sequences``, ``all`` for the nine). On each, for
every seed and method (``--methods``, :data:`METHODS`):

* ``C3F``: DCG meta-trained on the two meta-training settings (one run each), the MAML meta-update,
  then the meta policy fine-tuned on the held-out setting; ``C3F-mean``: the same runs, no
  meta-update (their element-wise mean fine-tuned), which measures what the averaging alone does;
* the baselines ``DCG``, ``QMIX``, ``DICG`` and ``RODE`` by sequential transfer: trained on the
  meta-training settings in turn, then fine-tuned on the held-out setting with the same settings
  and seed as C3F (``c3f.protocols``);
* ``anchor`` (``--anchor``, on by default): the TorchRL anchor of issue 12 (``c3f.anchors``: shared
  MultiAgentMLP 2 x 256 Tanh agents, VDNMixer, QMixerLoss TD(0), SoftUpdate 0.005, Adam 5e-4,
  32 battles per poll of 800 frames, 100 gradient steps per poll on 256 transitions of a 100k
  replay, epsilon 1 -> 0.05 over 50k frames, reward / 5) trained from scratch on the held-out
  setting for ``--anchor-frames``: what TorchRL's own components reach on the same battles.

Every training run and fine-tuning uses the skirmish trainer settings
(``c3f.meta.presets.skirmish_trainer_config``: 8 battles per poll, four gradient steps per battle
on batches of 8 whole battles from a replay of 2000, the reward / 5, Polyak targets) unless a flag
says otherwise.

Every policy is evaluated greedily on the same ``--eval-battles`` fixed battles of the held-out
setting (seeds 10000, 10001, ...) before fine-tuning and every ``--eval-every`` fine-tuning
battles: the win rate and the allied health lost (the paper's "alliance loss", 0 = no health lost,
1 = the whole team dead). The references on those battles are each algorithm's untrained network
(its random init) and the scripted policies of ``c3f.envs.skirmish.policies`` (random,
attack-nearest, focus fire).

**The learning check comes first.** On the easiest setting run (``symmetric:2s3z_vs_2s3z`` when
it is among ``--sequences``, else the first), a method learned when its final win rate minus its
untrained network's, over at least :data:`LEARNING_SEEDS` seeds, has a 95 % bootstrap interval
whose lower end is at least :data:`LEARNING_MARGIN`. The comparison table is written only when
every method passes; otherwise ``table.md`` says which did not (or that there are too few seeds
for a verdict) and gives the learning check alone (the curves are drawn either way, for
diagnosis).

Outputs, under ``--outdir``:

* ``fig6.csv``: one row per sequence, method, seed and evaluation (fine-tuning battles and frames
  before it, win rate, allied health lost, greedy return);
* ``fig6.png``: win rate (top) and allied health lost (bottom) per sequence against the fine-tuning
  battles, mean over seeds with the 95 % bootstrap band, one line per method, the scripted
  references dotted;
* ``table.md``: the learning check, then (if it passes) the final win rate and health lost per
  sequence and method, mean [95 % CI over seeds], with the frames each method trained on before
  and during fine-tuning;
* ``runs/<hash>/<sequence>/<algorithm>/seed<s>/``: the meta-learners' checkpoints and CSV logs,
  and each method's evaluations (``<method>_fig6.json``; RODE's also say whether its roles were
  clustered and list the actions in none of them at the last evaluation, which ``table.md``
  names); the anchor's evaluations in
  ``runs/anchor-<hash>/<sequence>/seed<s>.json`` (each hash over the settings its runs depend
  on). A rerun with the same settings resumes (finished jobs are read back; a killed run
  continues from its last checkpoint); adding methods, sequences, seeds or the anchor reuses what
  is there. The anchor has no checkpoint: a killed anchor run starts again.

The default is a QUICK configuration (``symmetric:2s3z_vs_2s3z``, C3F and QMIX, 2 seeds, 16 battles
per phase, hidden 16, 8 evaluation battles, a 1,600-frame anchor): a smoke test of the whole
protocol, not a result (2 min 44 s on the 2 CPU cores with two other runs beside it; untrained
battles run to their 120-step limit). ``--paper`` switches to a paper-scale
budget (the paper does not give its SMAC budget): 1,000 battles per meta-training setting, 3,000
fine-tuning battles (about 200k frames, the anchor's budget for a win rate of about 0.7 in the
issue), GRU 64, 32 evaluation battles, 10 seeds, the anchor at 280k frames -- CPU days for the
nine sequences and five methods on 2 cores. Flags given besides ``--paper`` override its values.

Run:
    python examples/c3f_skirmish.py [--sequences symmetric:2s3z_vs_2s3z] [--methods C3F,DCG,QMIX,DICG]
        [--seeds 0,1] [--paper] [--meta-train-episodes 16] [--meta-test-episodes 16] [--eval-every 8]
        [--no-anchor] [--anchor-frames 1600] [--outdir runs/c3f_skirmish] [--threads 1] [--jobs 1]
        [--backend local|ray] [--address host:port]

``--jobs 2`` runs two grid jobs at a time (``c3f.grid``: one per sequence, seed and method; C3F
and C3F-mean share their meta-training runs, so they are one job; the anchor of a sequence and seed
is one more), ``--backend ray`` runs them as Ray tasks (on a local Ray of ``--jobs`` CPUs, or on
the cluster at ``--address``); the outputs are the one-process run's. SIGTERM / Ctrl-C stops every
run at its next poll with a checkpoint, on Ray too (exit 143 / 130; the anchor keeps no
checkpoint and trains again); the same command resumes.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from c3f.algorithms import Algorithm, make_algorithm  # noqa: E402
from c3f.anchors import VDNAnchorConfig, greedy_outcomes, train_anchor  # noqa: E402
from c3f.console import quiet_third_party_logs  # noqa: E402
from c3f.envs import task_sequence  # noqa: E402
from c3f.envs.skirmish.core import action_name  # noqa: E402
from c3f.envs.skirmish.policies import scripted_references  # noqa: E402
from c3f.envs.skirmish.tasks import SEQUENCES  # noqa: E402
from c3f.evaluation import bootstrap_ci, interval_text  # noqa: E402
from c3f.grid import exit_cleanly_on_stop, run_grid  # noqa: E402
from c3f.meta import MetaLearner, MetaRates, greedy_episodes  # noqa: E402
from c3f.meta.learner import META_TARGETS, saved_evaluations  # noqa: E402
from c3f.meta.presets import skirmish_q_learning_settings, skirmish_trainer_config  # noqa: E402
from c3f.modules.rode import ROLE_SPACE_RULES, actions_in_no_role  # noqa: E402
from c3f.protocols import Method  # noqa: E402
from c3f.recipes import (  # noqa: E402
    parse_recipe_config,
    require,
    require_grid_flags,
    require_multiples,
    settings_digest,
)

#: The methods by label: Fig. 6's and C3F's ablation without a meta-update. RODE clusters its
#: roles after 50,000 env steps of a run (its default, RODE's): before, it acts on equal action
#: values, so short budgets leave it there.
METHODS: dict[str, Method] = {
    "C3F": Method("dcg", "c3f", "maml"),
    "C3F-mean": Method("dcg", "c3f", "mean"),
    "DCG": Method("dcg", "transfer"),
    "QMIX": Method("qmix", "transfer"),
    "DICG": Method("dicg", "transfer"),
    "RODE": Method("rode", "transfer"),
}
#: ``--methods all``: Fig. 6's methods.
FIG6 = ("C3F", "DCG", "QMIX", "DICG", "RODE")
#: The label of the TorchRL anchor in the outputs.
ANCHOR = "anchor"
#: The evaluation battles are seeded EVAL_SEED, EVAL_SEED + 1, ... (disjoint from training's).
EVAL_SEED = 10_000
#: The chosen trainer settings, whose values are the defaults of the training flags below.
TRAINER = skirmish_trainer_config()
#: The easiest setting, where the learning check runs.
EASIEST = "symmetric:2s3z_vs_2s3z"
#: A method learned when the lower end of the 95 % interval of (final - untrained) win rate is at
#: least this: one battle in ten more than its untrained network wins, with confidence over seeds.
LEARNING_MARGIN = 0.1
#: ... over at least this many seeds (one seed's interval is its point: no confidence at all).
LEARNING_SEEDS = 2
#: The learning check's column: learned, did not, too few seeds.
VERDICTS = {True: "yes", False: "no", None: "no verdict (one seed)"}
#: The episode metrics read at every evaluation battle's last step.
FINAL_KEYS = (("next", "win"), ("next", "ally_hp_loss"))


@dataclass
class Config:
    """Every setting of the recipe; each field is also a ``--flag`` (booleans are switches)."""

    sequences: str = EASIEST  # comma-separated "<group>:<held-out setting>" keys, or "all"
    methods: str = "C3F,QMIX"  # comma-separated labels of METHODS, "all" (FIG6), or "none" (the anchor alone)
    seeds: str = "0,1"  # comma-separated run seeds
    meta_train_episodes: int = 16  # battles per meta-training setting
    meta_test_episodes: int = 16  # fine-tuning battles on the held-out setting
    eval_every: int = 8  # fine-tuning battles between greedy evaluations
    eval_battles: int = 8  # fixed battles per evaluation
    hidden_size: int = 16  # GRU size of every algorithm's agents
    episode_limit: int = 0  # battle length override for every setting (0: the settings' own, 120 steps)
    batch_episodes: int = TRAINER.batch_episodes  # battles per gradient step
    meta_batch_episodes: int = 4  # battles of each MAML support and query batch
    buffer_episodes: int = TRAINER.buffer_episodes  # replay capacity in battles
    # battles collected at once (one batched env); divides every count
    episodes_per_poll: int = TRAINER.episodes_per_poll
    updates_per_episode: int = TRAINER.updates_per_episode  # gradient steps per collected battle
    # env steps of the linear epsilon schedule, 1 -> 0.05
    eps_anneal_steps: int = skirmish_q_learning_settings()["eps_anneal_steps"]
    fine_tune_eps_start: float = 0.3  # every method's fine-tuning starts from this epsilon ...
    fine_tune_eps_anneal_steps: int = 20_000  # ... and anneals it to 0.05 over this many env steps
    # The meta-update rates of the navigation recipe (chosen there, not tuned on the battles). On
    # the "4 x 8" battles they move the meta policy about 2e-4 from the sub-tasks' mean, and larger
    # outer rates raise its TD loss on the meta-training replays (docs/skirmish/fig6_2s3z_4x8/):
    # with them C3F is, in effect, that mean. examples/c3f_skirmish_starts.py --outer-rates measures
    # it. With --meta-targets sub-task, see below.
    alpha: float = 0.01  # MAML inner rate, eq. (4)
    beta_utility: float = 0.002  # outer rate of the encoder and utility module, eq. (5)
    beta_payoff: float = 0.0016  # outer rate of DCG's payoff module, eq. (5)
    meta_updates: int = 1  # steps of eq. (5), each on fresh support and query batches
    # what the meta-update's TD losses bootstrap from: "self" (the parameters they are evaluated
    # at) or "sub-task" (each meta-training run's own trained network, frozen). On the 1000-battle
    # runs "self" diverges at outer rates that move the mean at all, while "sub-task" with
    # --beta-utility 0.1 --beta-payoff 0.08 --meta-updates 50 lowers the TD loss on both
    # meta-training replays (docs/skirmish/fig6_2s3z_m1000/)
    meta_targets: str = "self"
    # DCG's TD target: its max-plus through torch.compile, 12-15 % less time per update on a 2-core
    # CPU after ~12 s of compilation per batch shape (docs/throughput.md); not bit-for-bit eager
    compile_max_plus: bool = False
    # RODE's env steps before it clusters its action representations into roles (its default,
    # rode.yaml's, was set for runs of millions of steps; until then every action value is equal).
    # The count carries over from a run to the next, as the parameters do.
    rode_role_update_steps: int = 50_000
    # how RODE's clusters of actions become role action spaces: "smac" (the reference's rule, which
    # drops a cluster of a single action, so that action is in no role: on asymmetric_1 it left an
    # enemy no role could attack) or "clusters" (every non-empty cluster a role)
    rode_role_space_rule: str = "smac"
    # every battle of the methods and the anchor on the compiled core (SkirmishCore(compile=True):
    # the same rules, positions to float rounding, so not bit-for-bit the eager battles); about
    # 1 min of compilation per process (one graph per batch size: the poll's, the evaluation's)
    compile_core: bool = False
    anchor: bool = True  # run the TorchRL anchor on every held-out setting
    anchor_frames: int = 1600  # the anchor's training frames (multiples of its 800-frame poll)
    anchor_eval_every_frames: int = 800
    # battles between the checkpoints of every training run (0: every --eval-every). A checkpoint
    # holds the replay (about 0.9 GB once 2000 battles are in it), so a short interval at a
    # learning budget costs more than the training.
    checkpoint_every: int = 0
    bootstrap_resamples: int = 10_000
    outdir: str = "runs/c3f_skirmish"
    threads: int = 1  # torch intra-op threads per process
    # grid jobs (one per sequence, seed and method, C3F and C3F-mean together, and one per sequence
    # and seed for the anchor) run in this many processes at once; a job is one core's work
    # (--threads 1)
    jobs: int = 1
    backend: str = "local"  # "local": processes on this machine; "ray": Ray tasks (pip install 'c3f[ray]')
    address: str = (
        ""  # --backend ray: the cluster to join ("host:port", "auto"); empty: a local Ray of --jobs CPUs
    )
    paper: bool = False  # the paper-scale configuration (PAPER below)


#: ``--paper``: a paper-scale budget (the paper gives none for its SMAC runs); not run by the tests.
PAPER = dict(
    sequences="all",
    methods="all",
    seeds=",".join(str(s) for s in range(10)),
    meta_train_episodes=1000,
    meta_test_episodes=3000,
    eval_every=200,
    eval_battles=32,
    hidden_size=64,
    meta_batch_episodes=16,
    anchor_frames=280_000,
    anchor_eval_every_frames=40_000,
)

#: The anchor's settings: the issue's, fixed (only its budget is a flag).
ANCHOR_CONFIG = VDNAnchorConfig(
    mixer="vdn",
    hidden_size=256,
    depth=2,
    activation="tanh",
    worlds=32,
    steps_per_batch=25,
    buffer_size=100_000,
    batch_size=256,
    updates_per_batch=100,
    lr=5e-4,
    gamma=0.99,
    tau=0.005,
    max_grad_norm=10.0,
    eps_anneal_frames=50_000,
    reward_loc=0.0,
    reward_scale=5.0,
)


def parse_config(argv: list[str] | None = None) -> Config:
    parser, cfg = parse_recipe_config(Config, PAPER, argv, description=__doc__.split("\n")[0])
    try:
        sequences, methods, seeds = sequence_list(cfg), method_list(cfg), seed_list(cfg)
    except ValueError as error:
        parser.error(str(error))
    if not sequences or not seeds or not (methods or cfg.anchor):
        parser.error(
            f"--sequences {cfg.sequences!r} --methods {cfg.methods!r} --seeds {cfg.seeds!r} (anchor: "
            f"{cfg.anchor}); expected sequences, seeds and at least one method or the anchor"
        )
    require(
        parser,
        cfg,
        "positive_int",
        "meta_train_episodes",
        "meta_test_episodes",
        "eval_every",
        "eval_battles",
        "hidden_size",
        "batch_episodes",
        "meta_batch_episodes",
        "buffer_episodes",
        "episodes_per_poll",
        "updates_per_episode",
        "eps_anneal_steps",
        "fine_tune_eps_anneal_steps",
        "rode_role_update_steps",
        "anchor_frames",
        "anchor_eval_every_frames",
        "bootstrap_resamples",
        "threads",
    )
    require_grid_flags(parser, cfg)
    if cfg.episode_limit < 0:
        parser.error(f"--episode-limit {cfg.episode_limit}; expected an int >= 0 (0: the settings' own)")
    if cfg.checkpoint_every < 0:
        parser.error(
            f"--checkpoint-every {cfg.checkpoint_every}; expected an int >= 0 (0: every --eval-every)"
        )
    require_multiples(
        parser, cfg, "episodes_per_poll", "meta_train_episodes", "meta_test_episodes", "eval_every"
    )
    if cfg.meta_test_episodes % cfg.eval_every:
        parser.error(
            f"--eval-every {cfg.eval_every}; expected a divisor of --meta-test-episodes {cfg.meta_test_episodes}"
        )
    poll = ANCHOR_CONFIG.frames_per_batch
    for name in ("anchor_frames", "anchor_eval_every_frames"):
        if getattr(cfg, name) % poll:
            parser.error(
                f"--{name.replace('_', '-')} {getattr(cfg, name)}; expected a multiple of the anchor's poll, {poll} frames"
            )
    if "C3F" in methods and 2 * cfg.meta_batch_episodes > cfg.meta_train_episodes:
        parser.error(
            f"--meta-batch-episodes {cfg.meta_batch_episodes}; expected at most half of "
            f"--meta-train-episodes {cfg.meta_train_episodes} (C3F's support + query batches of distinct battles)"
        )
    require(parser, cfg, "unit_interval", "fine_tune_eps_start")
    require(parser, cfg, "nonnegative_real", "alpha", "beta_utility", "beta_payoff")
    require(parser, cfg, "positive_int", "meta_updates")
    if cfg.meta_targets not in META_TARGETS:
        parser.error(f"--meta-targets {cfg.meta_targets!r}; expected one of {list(META_TARGETS)}")
    if cfg.rode_role_space_rule not in ROLE_SPACE_RULES:
        parser.error(
            f"--rode-role-space-rule {cfg.rode_role_space_rule!r}; expected one of {list(ROLE_SPACE_RULES)}"
        )
    return cfg


def sequence_list(cfg: Config) -> list[str]:
    if cfg.sequences == "all":
        return list(SEQUENCES)
    keys = list(dict.fromkeys(k.strip() for k in cfg.sequences.split(",") if k.strip()))
    unknown = [k for k in keys if k not in SEQUENCES]
    if unknown:
        raise ValueError(
            f"--sequences {cfg.sequences!r}: {unknown} unknown; expected 'all' or keys of {list(SEQUENCES)}"
        )
    return keys


def method_list(cfg: Config) -> list[str]:
    if cfg.methods == "all":
        return list(FIG6)
    if cfg.methods == "none":  # the anchor alone
        return []
    labels = list(dict.fromkeys(m.strip() for m in cfg.methods.split(",") if m.strip()))
    unknown = [m for m in labels if m not in METHODS]
    if unknown:
        raise ValueError(
            f"--methods {cfg.methods!r}: {unknown} unknown; expected 'all' or labels of {list(METHODS)}"
        )
    return labels


def seed_list(cfg: Config) -> list[int]:
    try:
        seeds = [int(s) for s in cfg.seeds.split(",") if s.strip()]
    except ValueError:
        seeds = [-1]
    if any(s < 0 for s in seeds):
        raise ValueError(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
    return seeds


#: The settings the anchor's runs depend on (the rest are the methods').
ANCHOR_SETTINGS = (
    "anchor_frames",
    "anchor_eval_every_frames",
    "eval_battles",
    "episode_limit",
    "compile_core",
)


#: The settings that are not the methods' training settings: what is run (sequences, methods,
#: seeds: adding some reuses the rest), where and how fast, the read-back, and the anchor's.
NOT_TRAINING_SETTINGS = (
    "sequences",
    "methods",
    "seeds",
    "outdir",
    "threads",
    "jobs",
    "backend",
    "address",
    "checkpoint_every",
    "bootstrap_resamples",
    "paper",
    "anchor",
    "anchor_frames",
    "anchor_eval_every_frames",
)


def run_dir(cfg: Config) -> Path:
    """``outdir/runs/<hash of the methods' training settings>``: reruns resume, changed settings
    start afresh."""
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in NOT_TRAINING_SETTINGS}
    return Path(cfg.outdir) / "runs" / settings_digest(settings)


def anchor_dir(cfg: Config) -> Path:
    """``outdir/runs/anchor-<hash of the anchor's settings>``."""
    return (
        Path(cfg.outdir) / "runs" / f"anchor-{settings_digest({k: getattr(cfg, k) for k in ANCHOR_SETTINGS})}"
    )


def _folder(sequence: str) -> str:
    return sequence.replace(":", "-")


def make_sequence(cfg: Config, sequence: str):
    """The task sequence, every setting's episode limit replaced if asked."""
    seq = task_sequence("skirmish", sequence, **({"compile_core": True} if cfg.compile_core else {}))
    return seq if cfg.episode_limit <= 0 else seq.replace_config(episode_limit=cfg.episode_limit)


# -- the learners and their evaluations -----------------------------------------------------------
def make_method_algorithm(cfg: Config, name: str, fine_tune: bool = False) -> Algorithm:
    """The algorithm ``name`` for the training runs, or (``fine_tune``) for the fine-tuning."""
    settings = {
        **skirmish_q_learning_settings(),
        "hidden_size": cfg.hidden_size,
        "eps_anneal_steps": cfg.eps_anneal_steps,
        **({"compile_max_plus": True} if name == "dcg" and cfg.compile_max_plus else {}),
        **(
            {"role_update_steps": cfg.rode_role_update_steps, "role_space_rule": cfg.rode_role_space_rule}
            if name == "rode"
            else {}
        ),
    }
    algorithm = make_algorithm(name, **settings)
    if fine_tune:
        algorithm = algorithm.replace(
            eps_start=cfg.fine_tune_eps_start, eps_anneal_steps=cfg.fine_tune_eps_anneal_steps
        )
    return algorithm


def make_learner(cfg: Config, sequence: str, seed: int, algorithm: str) -> MetaLearner:
    """The meta-learner of one sequence, algorithm and seed, shared by every method of the algorithm."""
    return MetaLearner(
        make_sequence(cfg, sequence),
        make_method_algorithm(cfg, algorithm),
        trainer=skirmish_trainer_config(
            batch_episodes=cfg.batch_episodes,
            buffer_episodes=cfg.buffer_episodes,
            episodes_per_poll=cfg.episodes_per_poll,
            updates_per_episode=cfg.updates_per_episode,
        ),
        # beta_payoff names DCG's payoff group; the other algorithms have none
        rates=MetaRates(alpha=cfg.alpha, beta=cfg.beta_utility, groups={"payoff": cfg.beta_payoff}),
        meta_train_episodes=cfg.meta_train_episodes,
        meta_test_episodes=cfg.meta_test_episodes,
        meta_updates=cfg.meta_updates,
        meta_targets=cfg.meta_targets,
        support_batch_episodes=cfg.meta_batch_episodes,
        query_batch_episodes=cfg.meta_batch_episodes,
        eval_every=cfg.eval_every,
        # the learner's own greedy evaluation (returns only) is kept minimal: the battles of the
        # figure are played by evaluate_params on the parameters it saves at every evaluation
        eval_episodes=1,
        fine_tune_algorithm=make_method_algorithm(cfg, algorithm, fine_tune=True),
        checkpoint_every=cfg.checkpoint_every or cfg.eval_every,
        seed=seed,
        workdir=run_dir(cfg) / _folder(sequence) / algorithm / f"seed{seed}",
    )


def evaluate_params(cfg: Config, algorithm: Algorithm, params, task) -> dict[str, float]:
    """Win rate, allied health lost and return of the greedy policy on the fixed evaluation battles."""
    out = greedy_episodes(
        algorithm, params, task, worlds=cfg.eval_battles, seed=EVAL_SEED, final_keys=FINAL_KEYS
    )
    return {
        "win": float(np.mean(out[FINAL_KEYS[0]])),
        "ally_hp_loss": float(np.mean(out[FINAL_KEYS[1]])),
        "return": float(np.mean(out["return"])),
    }


def _save_json(value, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=1))
    tmp.replace(path)  # atomic: a killed run never leaves half a file


def run_method(cfg: Config, sequence: str, seed: int, label: str) -> dict:
    """One method on one sequence and seed: ``{"evals": [{"episode", "frames", "win",
    "ally_hp_loss", "return"}], "untrained": {...}, "pretrain_frames"}``; read back when done."""
    method = METHODS[label]
    learner = make_learner(cfg, sequence, seed, method.algorithm)
    path = learner.workdir / f"{label}_fig6.json"
    if path.exists():
        out = json.loads(path.read_text())
        if method.algorithm == "rode" and "roles_clustered" not in out:
            # a RODE run finished before its evaluations listed its roles: read them back once from
            # its saved evaluations (never by running the protocol, which would train if they are gone)
            evals = saved_evaluations(learner.workdir, method.make_protocol().test_phase)
            if evals is not None:
                out.update(role_coverage(TensorDict(evals["eval_params"][-1])))
                _save_json(out, path)
        return out
    result = method.make_protocol().run(learner)
    test = result.test
    lengths = np.cumsum([0.0, *(m["length"] for m in test.episode_metrics)])
    algorithm = learner.fine_tune_algorithm
    evals = [
        {
            "episode": episode,
            "frames": float(lengths[episode]),
            **evaluate_params(cfg, algorithm, params, learner.test_task),
        }
        for episode, params in zip(test.eval_at, test.eval_params, strict=True)
    ]
    out = {
        "evals": evals,
        # the algorithm's random init (the meta-training runs' common theta_0) on the same battles
        "untrained": evaluate_params(cfg, algorithm, learner.initial_params(), learner.test_task),
        "pretrain_frames": float(sum(m["length"] for r in result.train_results for m in r.episode_metrics)),
    }
    if method.algorithm == "rode":
        out.update(role_coverage(test.eval_params[-1]))
    _save_json(out, path)
    return out


def role_coverage(params) -> dict:
    """``{"roles_clustered", "actions_in_no_role"}`` of RODE's parameters ``params`` (their
    ``agents`` and ``clustering`` buffers): whether its roles were clustered, and the actions none
    of them may take (see ``actions_in_no_role``; before the clustering every role has every action)."""
    agents = params.get("agents")
    return {
        "roles_clustered": bool(params.get(("clustering", "clustered")) > 0.5),
        "actions_in_no_role": actions_in_no_role(agents.get("role_spaces"), agents.get("role_active")),
    }


def role_coverage_lines(cfg: Config, runs: dict) -> list[str]:
    """``table.md``'s lines on the actions each role-based run's roles leave out at its last
    evaluation (none when no run lists them)."""
    lines = []
    for sequence in sequence_list(cfg):
        for label in method_list(cfg):
            arms = [(s, runs[(sequence, label, s)]) for s in seed_list(cfg)]
            cells = [f"seed {s}: {_coverage_cell(arm)}" for s, arm in arms if "roles_clustered" in arm]
            if cells:
                lines.append(f"- {sequence}, {label}: " + "; ".join(cells) + ".")
    if not lines:
        return []
    return [
        "",
        "Actions in none of the roles at the last evaluation (an agent's greedy action is in its role",
        "unless the role allows none of its available actions):",
        "",
        *lines,
    ]


def _coverage_cell(arm: dict) -> str:
    if not arm["roles_clustered"]:
        return "roles not clustered (every action in every role)"
    actions = arm["actions_in_no_role"]
    return ", ".join(f"{action_name(a)} ({a})" for a in actions) if actions else "none"


def run_anchor(cfg: Config, sequence: str, seed: int) -> dict:
    """The TorchRL anchor from scratch on the held-out setting, evaluated on the same battles."""
    path = anchor_dir(cfg) / _folder(sequence) / f"seed{seed}.json"
    if path.exists():
        return json.loads(path.read_text())
    task = make_sequence(cfg, sequence).test_task
    evals: list[dict] = []

    def evaluate(policy) -> float:
        out = greedy_outcomes(policy, task, worlds=cfg.eval_battles, seed=EVAL_SEED, final_keys=FINAL_KEYS)
        evals.append(
            {
                "win": float(np.mean(out[FINAL_KEYS[0]])),
                "ally_hp_loss": float(np.mean(out[FINAL_KEYS[1]])),
                "return": float(np.mean(out["return"])),
            }
        )
        return evals[-1]["win"]

    result = train_anchor(
        task,
        ANCHOR_CONFIG,
        total_frames=cfg.anchor_frames,
        seed=seed,
        eval_every_frames=cfg.anchor_eval_every_frames,
        evaluate=evaluate,
    )
    for row, (frames, episodes, _) in zip(evals, result.evaluations, strict=True):
        row.update(episode=episodes, frames=float(frames))
    out = {"evals": evals, "untrained": dict(evals[0]), "pretrain_frames": 0.0}
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_json(out, path)
    return out


def references(cfg: Config, sequence: str) -> dict[str, dict[str, float]]:
    """The scripted policies on the evaluation battles of the held-out setting."""
    scenario = make_sequence(cfg, sequence).test_task.config
    return scripted_references(scenario, battles=cfg.eval_battles, seed=EVAL_SEED)


# -- the learning check, the table and the figure -------------------------------------------------
def labels(cfg: Config) -> list[str]:
    return [*method_list(cfg), *([ANCHOR] if cfg.anchor else [])]


def learning_check(cfg: Config, runs: dict) -> tuple[str, list[dict]]:
    """On the easiest setting run, per method: the final and untrained win rates over seeds and
    whether the method learned (:data:`LEARNING_MARGIN`). ``runs[(sequence, label, seed)]`` are
    :func:`run_method` / :func:`run_anchor` outputs."""
    sequences = sequence_list(cfg)
    setting = EASIEST if EASIEST in sequences else sequences[0]
    rows = []
    for label in labels(cfg):
        arms = [runs[(setting, label, s)] for s in seed_list(cfg)]
        final = np.array([a["evals"][-1]["win"] for a in arms])
        untrained = np.array([a["untrained"]["win"] for a in arms])
        gain = bootstrap_ci(final - untrained, n_resamples=cfg.bootstrap_resamples)
        rows.append(
            {
                "method": label,
                "untrained": float(untrained.mean()),
                "final": bootstrap_ci(final, n_resamples=cfg.bootstrap_resamples),
                "gain": gain,
                # None: too few seeds for a verdict
                "learned": bool(gain[1] >= LEARNING_MARGIN) if len(arms) >= LEARNING_SEEDS else None,
            }
        )
    return setting, rows


def write_table(cfg: Config, runs: dict, refs: dict, outdir: Path) -> str:
    setting, check = learning_check(cfg, runs)
    seeds = seed_list(cfg)
    lines = [
        f"# Fig. 6: {len(sequence_list(cfg))} held-out setting(s), {len(seeds)} seed(s)",
        "",
        f"{cfg.meta_train_episodes} battles per meta-training setting, {cfg.meta_test_episodes} fine-tuning "
        f"battles, GRU {cfg.hidden_size}; greedy evaluations on {cfg.eval_battles} fixed battles; "
        + (f"anchor {cfg.anchor_frames} frames" if cfg.anchor else "no anchor")
        + ". Mean [95 % percentile-bootstrap CI over seeds]"
        + (" (one seed: the interval is the point)." if len(seeds) == 1 else "."),
        "",
        f"## Learning check on {setting}",
        "",
        f"Learned: the lower end of the interval of (final - untrained) win rate is >= {LEARNING_MARGIN}, "
        f"over at least {LEARNING_SEEDS} seeds.",
        "",
        "| method | untrained win | final win | gain | learned |",
        "|---|---|---|---|---|",
    ]
    for row in check:
        lines.append(
            f"| {row['method']} | {row['untrained']:.2f} | {interval_text(*row['final'])} | {interval_text(*row['gain'])} | "
            f"{VERDICTS[row['learned']]} |"
        )
    ref = refs[setting]
    lines += [
        "",
        "Scripted on the same battles: " + ", ".join(f"{k} {v['win']:.2f}" for k, v in ref.items()) + ".",
        *role_coverage_lines(cfg, runs),
    ]
    failed = [row["method"] for row in check if row["learned"] is False]
    lines.append("")
    if failed or len(seeds) < LEARNING_SEEDS:
        why = (
            f"Learning check failed for {', '.join(failed)}"
            if failed
            else f"Fewer than {LEARNING_SEEDS} seeds: no learning verdict"
        )
        lines.append(
            f"**{why}: the comparison is not reported.** The curves of fig6.png and the rows of "
            "fig6.csv are there for diagnosis."
        )
    else:
        lines += [
            "## Comparison after fine-tuning",
            "",
            "| setting | method | frames before | frames fine-tuning | final win | final allied hp lost |",
            "|---|---|---|---|---|---|",
        ]
        for sequence in sequence_list(cfg):
            for label in labels(cfg):
                arms = [runs[(sequence, label, s)] for s in seeds]
                win = bootstrap_ci([a["evals"][-1]["win"] for a in arms], n_resamples=cfg.bootstrap_resamples)
                hp = bootstrap_ci(
                    [a["evals"][-1]["ally_hp_loss"] for a in arms], n_resamples=cfg.bootstrap_resamples
                )
                before = np.mean([a["pretrain_frames"] for a in arms])
                during = np.mean([a["evals"][-1]["frames"] for a in arms])
                lines.append(
                    f"| {sequence} | {label} | {before:.0f} | {during:.0f} | {interval_text(*win)} | {interval_text(*hp)} |"
                )
    text = "\n".join(lines) + "\n"
    (outdir / "table.md").write_text(text)
    return text


def write_csv(cfg: Config, runs: dict, outdir: Path) -> None:
    with open(outdir / "fig6.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["sequence", "method", "seed", "episode", "frames", "win", "ally_hp_loss", "return"])
        for (sequence, label, seed), arm in runs.items():
            for e in arm["evals"]:
                writer.writerow(
                    [
                        sequence,
                        label,
                        seed,
                        e["episode"],
                        e["frames"],
                        e["win"],
                        e["ally_hp_loss"],
                        e["return"],
                    ]
                )


def plot_fig6(cfg: Config, runs: dict, refs: dict, path: Path) -> None:
    sequences, seeds = sequence_list(cfg), seed_list(cfg)
    fig = Figure(figsize=(max(6.0, 4.0 * len(sequences)), 6.5))
    FigureCanvasAgg(fig)
    for column, sequence in enumerate(sequences):
        for row, (metric, name) in enumerate((("win", "win rate"), ("ally_hp_loss", "allied hp lost"))):
            ax = fig.add_subplot(2, len(sequences), row * len(sequences) + column + 1)
            for label in labels(cfg):
                arms = [runs[(sequence, label, s)]["evals"] for s in seeds]
                x = [e["episode"] for e in arms[0]]
                values = np.array([[e[metric] for e in evals] for evals in arms])
                mean, lo, hi = bootstrap_ci(values, n_resamples=cfg.bootstrap_resamples)
                ax.plot(x, mean, marker="o", markersize=3, label=label)
                ax.fill_between(x, lo, hi, alpha=0.2)
            for k, (ref, value) in enumerate(refs[sequence].items()):
                ax.axhline(value[metric], color="grey", linestyle=(0, (1, 1 + k)), linewidth=1, label=ref)
            ax.set_ylim(-0.05, 1.05)
            ax.set_xlabel("fine-tuning battles")
            if column == 0:
                ax.set_ylabel(name)
            if row == 0:
                ax.set_title(sequence, fontsize=9)
    fig.axes[0].legend(fontsize=7)
    fig.suptitle(f"Greedy evaluations, mean over {len(seeds)} seed(s), 95 % bootstrap CI", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


def grid(cfg: Config) -> list[tuple[str, int, tuple[str, ...]]]:
    """The recipe's jobs ``(sequence, seed, labels)``: one per sequence, seed and (algorithm,
    protocol) of the methods (the methods of one share its runs: C3F and C3F-mean the meta-training
    runs, so they are one job; the others write files of their own), and one per sequence and seed
    for the anchor."""
    groups: dict[tuple[str, ...], list[str]] = {}
    for label in method_list(cfg):
        groups.setdefault((METHODS[label].algorithm, METHODS[label].protocol), []).append(label)
    if cfg.anchor:
        groups[(ANCHOR,)] = [ANCHOR]
    return [
        (sequence, seed, tuple(labels))
        for sequence in sequence_list(cfg)
        for seed in seed_list(cfg)
        for labels in groups.values()
    ]


def run_job(cfg: Config, sequence: str, seed: int, labels: tuple[str, ...]) -> dict[str, dict]:
    """One grid job: ``{label: result}`` of :func:`run_method` (or :func:`run_anchor`)."""
    torch.set_num_threads(cfg.threads)
    out = {}
    for label in labels:
        out[label] = (
            run_anchor(cfg, sequence, seed) if label == ANCHOR else run_method(cfg, sequence, seed, label)
        )
        print(
            f"{sequence} {label} seed {seed}: final win rate {out[label]['evals'][-1]['win']:.2f}", flush=True
        )
    return out


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    jobs = grid(cfg)
    # SIGTERM / SIGINT stop every run at its next checkpoint; the same command resumes.
    with exit_cleanly_on_stop():
        results = run_grid(
            run_job,
            [(cfg, *job) for job in jobs],
            processes=cfg.jobs,
            backend=cfg.backend,
            address=cfg.address,
        )
        done = {
            (sequence, label, seed): result[label]
            for (sequence, seed, _), result in zip(jobs, results, strict=True)
            for label in result
        }
        refs = {sequence: references(cfg, sequence) for sequence in sequence_list(cfg)}
        # the outputs list the runs in the order of the flags, whatever order the jobs ran in
        runs = {
            (sequence, label, seed): done[(sequence, label, seed)]
            for sequence in sequence_list(cfg)
            for seed in seed_list(cfg)
            for label in [*method_list(cfg), *([ANCHOR] if cfg.anchor else [])]
        }
        write_csv(cfg, runs, outdir)
        plot_fig6(cfg, runs, refs, outdir / "fig6.png")
        print(write_table(cfg, runs, refs, outdir))


if __name__ == "__main__":
    main(sys.argv[1:])
