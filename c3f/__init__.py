"""c3f: meta-learned Deep Coordination Graphs for robot teams whose members crash and are replaced.

Subpackages: :mod:`c3f.modules` (coordination graphs, max-plus, DCG network and actor),
:mod:`c3f.objectives` (the DCG loss), :mod:`c3f.meta` (the C3F meta-update) and :mod:`c3f.envs`
(env families and their task registry).
"""

from c3f import envs, meta, modules, objectives

__version__ = "0.1.0"

__all__ = ["envs", "meta", "modules", "objectives"]
