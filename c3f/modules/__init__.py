"""DCG building blocks: coordination graphs, max-plus, and the TensorDict modules of the network and actor."""

from c3f.modules.actors import DCGActor, MaxPlusActionSelector
from c3f.modules.encoder import MultiAgentGRUEncoder
from c3f.modules.graph import CoordinationGraph, edge_mask_from_adjacency, edge_mask_from_positions
from c3f.modules.heads import PayoffHead, StateValueHead, UtilityHead
from c3f.modules.maxplus import brute_force_argmax, joint_q, max_plus
from c3f.modules.network import DCGValueNetwork

__all__ = [
    "CoordinationGraph",
    "DCGActor",
    "DCGValueNetwork",
    "MaxPlusActionSelector",
    "MultiAgentGRUEncoder",
    "PayoffHead",
    "StateValueHead",
    "UtilityHead",
    "brute_force_argmax",
    "edge_mask_from_adjacency",
    "edge_mask_from_positions",
    "joint_q",
    "max_plus",
]
