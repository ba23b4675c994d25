"""Building blocks: coordination graphs, max-plus, the DCG network, the GRU agents and mixers of the
value-decomposition baselines, UPDeT's transformer agents, DICG's implicit coordination graph, and
the actors."""

from c3f.modules.actors import DCGActor, EpsilonGreedyActor, GreedyActionSelector, MaxPlusActionSelector
from c3f.modules.agents import GRUAgentNetwork
from c3f.modules.dicg import DICGHead
from c3f.modules.encoder import MultiAgentGRUEncoder
from c3f.modules.graph import CoordinationGraph, edge_mask_from_adjacency, edge_mask_from_positions
from c3f.modules.heads import PayoffHead, StateValueHead, UtilityHead
from c3f.modules.maxplus import brute_force_argmax, joint_q, max_plus
from c3f.modules.mixers import QMixer, QTranJointNetwork, SumMixer
from c3f.modules.network import DCGValueNetwork
from c3f.modules.population import PopulationPolicy
from c3f.modules.rode import ActionModel, RODEAgents, RoleActionValues, RoleSelector
from c3f.modules.updet import UPDeTAgentNetwork

__all__ = [
    "PopulationPolicy",
    "CoordinationGraph",
    "DCGActor",
    "DCGValueNetwork",
    "EpsilonGreedyActor",
    "GRUAgentNetwork",
    "GreedyActionSelector",
    "MaxPlusActionSelector",
    "MultiAgentGRUEncoder",
    "PayoffHead",
    "QMixer",
    "QTranJointNetwork",
    "StateValueHead",
    "SumMixer",
    "UPDeTAgentNetwork",
    "ActionModel",
    "DICGHead",
    "RODEAgents",
    "RoleActionValues",
    "RoleSelector",
    "UtilityHead",
    "brute_force_argmax",
    "edge_mask_from_adjacency",
    "edge_mask_from_positions",
    "joint_q",
    "max_plus",
]
