"""c3f: meta-learned Deep Coordination Graphs for robot teams whose members crash and are replaced."""

__version__ = "0.1.0"
