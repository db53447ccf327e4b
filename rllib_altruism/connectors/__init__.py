"""Learner connector pieces of the altruism algorithm family."""

from rllib_altruism.connectors.altruism_advantages import AltruismAdvantages
from rllib_altruism.connectors.neighbour_signals import (
    AddNeighbourSignalsToBatch,
    robot_module_index,
)

__all__ = ["AddNeighbourSignalsToBatch", "AltruismAdvantages", "robot_module_index"]
