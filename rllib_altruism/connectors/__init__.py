"""Learner connector pieces of the NeighbourPPO family (AltruismPPO, IPPO, MFPPO, CoPO)."""

from rllib_altruism.connectors.neighbour_advantages import NeighbourAdvantages
from rllib_altruism.connectors.neighbour_signals import AddNeighbourSignalsToBatch, robot_index

__all__ = ["AddNeighbourSignalsToBatch", "NeighbourAdvantages", "robot_index"]
