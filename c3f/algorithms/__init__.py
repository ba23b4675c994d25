"""The algorithms of c3f, as siblings: a config dataclass and a :class:`Algorithm` each.

:data:`ALGORITHMS` names them; :func:`make_algorithm` builds one from its name and config fields.
DCG is what C3F meta-learns; QMIX, QTRAN, UPDeT, DICG and RODE are the paper's value-based baselines, IQL
and VDN the usual anchors. Every one of them runs through the same trainer, meta-learner and protocols.
"""

from c3f.algorithms.common import Algorithm, AlgorithmConfig, Components, QLearningAlgorithm, QLearningConfig
from c3f.algorithms.dcg import DCG, DCGConfig
from c3f.algorithms.dicg import DICG, DICGConfig
from c3f.algorithms.iql import IQL, IQLConfig
from c3f.algorithms.qmix import QMIX, QMIXConfig
from c3f.algorithms.qtran import QTRAN, QTRANConfig
from c3f.algorithms.rode import RODE, RODEConfig
from c3f.algorithms.updet import UPDeT, UPDeTConfig
from c3f.algorithms.vdn import VDN, VDNConfig

__all__ = [
    "ALGORITHMS",
    "DCG",
    "DICG",
    "IQL",
    "QMIX",
    "QTRAN",
    "RODE",
    "VDN",
    "UPDeT",
    "Algorithm",
    "AlgorithmConfig",
    "Components",
    "DCGConfig",
    "DICGConfig",
    "IQLConfig",
    "QLearningAlgorithm",
    "QLearningConfig",
    "QMIXConfig",
    "QTRANConfig",
    "RODEConfig",
    "UPDeTConfig",
    "VDNConfig",
    "make_algorithm",
]

#: Every algorithm by its name.
ALGORITHMS: dict[str, type[Algorithm]] = {
    cls.name: cls for cls in (DCG, IQL, VDN, QMIX, QTRAN, UPDeT, DICG, RODE)
}


def make_algorithm(name: str, **config: object) -> Algorithm:
    """The algorithm ``name`` with its config built from ``config`` fields.

    Examples:
        >>> make_algorithm("qmix", hidden_size=32).config.hidden_size
        32
        >>> make_algorithm("ppo")
        Traceback (most recent call last):
        ...
        ValueError: name='ppo'; expected one of ['dcg', 'iql', 'vdn', 'qmix', 'qtran', 'updet', 'dicg', 'rode']
    """
    if name not in ALGORITHMS:
        raise ValueError(f"name={name!r}; expected one of {list(ALGORITHMS)}")
    cls = ALGORITHMS[name]
    return cls(cls.config_class(**config))
