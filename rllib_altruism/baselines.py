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
that step (the neighbours the env reports with the observation).

CoPO follows Peng et al. 2021 and decisionforce/CoPO (copo_code/copo/torch_copo/): one LCF
distribution N(mean, std) for all robots (in units of pi/2, mean = tanh of its parameter);
each agent's episode chunk draws its LCF from it; the advantage is
``cos(phi) A_i + sin(phi) A_nb`` with A_nb from the neighbour (mean-field) value head; a global
head gives A_G, and the LCF meta step (first order, `rllib_altruism.torch.learner`) ascends
the global surrogate. Differences from the reference: the policy does not observe its LCF
(our env's observation has a fixed layout), the LCF is drawn per chunk the learner sees rather
than per episode in the env, and the meta gradient is taken per row rather than as the product
of batch means.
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
    # The neighbour features need each robot's neighbours and all robots of a world in one
    # episode: the multi-agent path has both, the vector env neither (issue 9 revisits it).
    default_vector_sampling = False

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
