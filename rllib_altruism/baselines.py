"""The three baselines of the paper: NeighbourPPO's machinery with another advantage mix.

| config        | mix (`rllib_altruism.mixing`) | extra value heads  | critic input               |
|---------------|-------------------------------|--------------------|----------------------------|
| `IPPOConfig`  | own                           | none               | obs                        |
| `MFPPOConfig` | own                           | none               | obs + mean neighbour o/a   |
| `CoPOConfig`  | coordinated (LCF phi)         | neighbour + global | obs                        |

Each config only sets what makes it that algorithm; sampling, GAE, standardisation, the loss
and the metrics are shared (`rllib_altruism.neighbour_ppo`). They are siblings of
`AltruismPPOConfig`, so AltruismPPO's own settings (`initial_alpha`, `alpha_bounds`) are not
theirs.

MFPPO follows mean-field MARL (Yang et al. 2018) on the critic side: the value of robot i
conditions on its observation and the mean of its neighbours' observations and actions at
that step (the neighbours the env reports with the observation, the actions they took then;
at RLlib's bootstrap row, where no action was sampled, the current policy's mean actions:
`rllib_altruism.connectors.neighbour_signals`). It samples on either path like the others.

CoPO follows Peng et al. 2021 and decisionforce/CoPO (copo_code/copo/torch_copo/): one LCF
distribution N(mean, std) for all robots (in units of pi/2, mean = tanh of its parameter,
both in the RLModule's state, so checkpointed and synced to the EnvRunners with the weights).
As in the reference, each robot draws its LCF phi once per episode on the sampling side,
clipped into [-1, 1], keeps it for the episode and observes it: an env-to-module piece
appends phi to the robot's observation (`rllib_altruism.connectors.lcf_observation`; the
env and its spaces stay as they are), on both sampling paths (a vector slot's episode is one
robot's episode in one world). The episode's observations store the draw, and the learner
mixes each row's advantage with the phi that row's observation carries,
``cos(phi pi/2) A_i + sin(phi pi/2) A_nb`` with A_nb from the neighbour (mean-field) value
head; a global head gives A_G, and the LCF meta step (`rllib_altruism.torch.learner`) ascends
the global surrogate through the same per-row LCFs. Differences from the reference:

* the meta step is first order per row (the sensitivity of the global surrogate to each
  row's log-probability times the derivative of that row's standardised mixed advantage,
  through the standardisation statistics) where the reference multiplies two batch means
  with the statistics held fixed; and it differentiates each row's own drawn LCF
  (reparameterised with its noise held fixed) where the reference draws fresh noise in the
  meta step;
* one meta step per iteration on the whole batch (the reference: several epochs of
  minibatch meta steps);
* the observed entry is phi in [-1, 1] (the reference appends (phi + 1) / 2, its
  observations lying in [0, 1]);
* the done rows of a robot (its action had no effect) leave the policy loss and the meta
  step, as for every algorithm of this package.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.utils.annotations import override

from rllib_altruism.mixing import MIX_COORDINATED, MIX_OWN
from rllib_altruism.neighbour_ppo import NeighbourPPO, NeighbourPPOConfig
from rllib_altruism.rl_module import MODEL_INITIAL_LCF_MEAN, MODEL_INITIAL_LCF_STD

# CoPO's defaults (decisionforce/CoPO): a selfish start, a narrow spread.
DEFAULT_INITIAL_LCF_MEAN = 0.0
DEFAULT_INITIAL_LCF_STD = 0.1


class IPPOConfig(NeighbourPPOConfig):
    """Independent PPO: one shared policy, each robot's own advantage only."""

    advantage_mix = MIX_OWN

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or IPPO)


class IPPO(NeighbourPPO):
    @classmethod
    @override(NeighbourPPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return IPPOConfig()


class MFPPOConfig(NeighbourPPOConfig):
    """Mean-field PPO: own advantage; the critic also sees the neighbours' mean obs and action."""

    advantage_mix = MIX_OWN
    critic_sees_neighbours = True

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or MFPPO)


class MFPPO(NeighbourPPO):
    @classmethod
    @override(NeighbourPPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return MFPPOConfig()


class CoPOConfig(NeighbourPPOConfig):
    """Coordinated Policy Optimisation: LCF-mixed advantage and the LCF meta step."""

    advantage_mix = MIX_COORDINATED
    neighbour_value_heads = True

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or CoPO)
        # CoPO's LCF is always meta-learned in the reference; meta_step=False fixes it.
        self.meta_step = True
        self.initial_lcf_mean = DEFAULT_INITIAL_LCF_MEAN
        self.initial_lcf_std = DEFAULT_INITIAL_LCF_STD

    @override(NeighbourPPOConfig)
    def training(
        self,
        *,
        initial_lcf_mean: float | None = NotProvided,
        initial_lcf_std: float | None = NotProvided,
        **kwargs,
    ) -> CoPOConfig:
        """Sets the training settings; NeighbourPPO's and PPO's arguments pass through.

        Args:
            initial_lcf_mean: Start mean of the LCF distribution, in (-1, 1), in units of pi/2
                (0 = selfish, 0.5 = 45 degrees, i.e. own and neighbour weighed equally).
            initial_lcf_std: Start std (> 0) of the LCF distribution, in units of pi/2
                (CoPO's default 0.1).

        Returns:
            This config.
        """
        super().training(**kwargs)
        self._set_provided(initial_lcf_mean=initial_lcf_mean, initial_lcf_std=initial_lcf_std)
        return self

    @override(NeighbourPPOConfig)
    def validate(self) -> None:
        super().validate()
        if not -1.0 < self.initial_lcf_mean < 1.0:
            raise ValueError(f"initial_lcf_mean {self.initial_lcf_mean!r} is outside (-1, 1)")
        if not self.initial_lcf_std > 0:
            raise ValueError(f"initial_lcf_std must be > 0, got {self.initial_lcf_std!r}")

    @override(NeighbourPPOConfig)
    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        # Each robot's LCF, drawn once per episode, appended to its observation (the module
        # docstring); the RLModule's observation space follows from this pipeline's output.
        from rllib_altruism.connectors.lcf_observation import AppendLCFToObservation
        from rllib_altruism.connectors.observation_batch import LatestObservationsToBatch

        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        pipeline.insert_before(LatestObservationsToBatch, AppendLCFToObservation())
        return pipeline

    @override(NeighbourPPOConfig)
    def _mix_model_config(self) -> dict[str, Any]:
        return {
            MODEL_INITIAL_LCF_MEAN: self.initial_lcf_mean,
            MODEL_INITIAL_LCF_STD: self.initial_lcf_std,
        }


class CoPO(NeighbourPPO):
    @classmethod
    @override(NeighbourPPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return CoPOConfig()
