"""c3f: meta-learned Deep Coordination Graphs for robot teams whose members crash and are replaced.

Subpackages: :mod:`c3f.modules` (coordination graphs, max-plus, the DCG network, GRU agents,
mixers, actors), :mod:`c3f.objectives` (the DCG and value-decomposition losses),
:mod:`c3f.algorithms` (DCG, IQL, VDN, QMIX as siblings, with a registry), :mod:`c3f.meta` (the
trainer and the C3F meta-learner) and :mod:`c3f.envs` (env families and their task registry).
"""

from c3f import algorithms, envs, meta, modules, objectives, protocols

__version__ = "0.1.0"

__all__ = ["algorithms", "envs", "meta", "modules", "objectives", "protocols"]
