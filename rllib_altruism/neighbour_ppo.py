"""NeighbourPPO: the machinery AltruismPPO, IPPO, MFPPO and CoPO share.

PPO with one policy shared by all robots (parameter sharing) whose surrogate reads an
advantage mixed from the robot's own and its neighbours' signal. The family differs only in
the mix (`rllib_altruism.mixing`), in which extra value heads the RLModule builds and in what
the critic sees; each algorithm's config sets those and adds its own settings:

| config              | mix           | extra value heads  | own settings                      |
|---------------------|---------------|--------------------|-----------------------------------|
| `AltruismPPOConfig` | `altruism`    | neighbour + global | `initial_alpha`, `alpha_bounds`   |
| `IPPOConfig`        | `own`         | none               |                                   |
| `MFPPOConfig`       | `own`         | none (critic sees the neighbours' mean obs and action) |
| `CoPOConfig`        | `coordinated` | neighbour + global | `initial_lcf_mean`, `initial_lcf_std` |

The pieces (see each file):

* `rllib_altruism.connectors`: infos -> columns, then A_MF / A_G / mixed advantage after
  RLlib's GAE piece (`NeighbourAdvantages`);
* `rllib_altruism.mixing`: the advantage mix, the only place where the algorithms differ;
* `rllib_altruism.rl_module.NeighbourPPOTorchRLModule`: the extra heads and alpha / LCF state;
* `rllib_altruism.learner` / `rllib_altruism.torch.learner`: pipeline wiring, extra value
  losses, the meta step (`NeighbourPPOLearner`, `NeighbourPPOTorchLearner`).

`NeighbourPPOConfig` itself sets no mix: build one of the four configs (or a subclass that
sets ``advantage_mix``).
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from rllib_altruism.callbacks import NeighbourPPOMetricsCallback
from rllib_altruism.connectors.neighbour_advantages import (
    DEFAULT_DONE_ROW_KEEP_SHARE,
    SIGNAL_GLOBAL,
    SIGNAL_MEAN_FIELD,
)
from rllib_altruism.mixing import MIXES
from rllib_altruism.rl_module import (
    DEFAULT_NUM_ROBOTS,
    MODEL_CRITIC_SEES_NEIGHBOURS,
    MODEL_NEIGHBOUR_VALUE_HEADS,
    MODEL_NUM_ROBOTS,
)

# The one policy all robots share. Not RLlib's DEFAULT_POLICY_ID: with that single ID RLlib
# treats the setup as single-agent and skips its multi-agent connector pieces.
SHARED_POLICY_ID = "shared_policy"

# R^MF: mean reward of the robot's neighbours; or the mean reward of all robots.
NEIGHBOUR_SIGNAL_MEAN_FIELD = SIGNAL_MEAN_FIELD
NEIGHBOUR_SIGNAL_GLOBAL = SIGNAL_GLOBAL
NEIGHBOUR_SIGNALS = (NEIGHBOUR_SIGNAL_MEAN_FIELD, NEIGHBOUR_SIGNAL_GLOBAL)

MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH = 200
# model_config switches that make RLlib's default RLModule stateful (recurrent).
STATEFUL_MODEL_KEYS = ("use_lstm", "use_attention")
# One Adam step per training iteration; Adam makes the step ~lr whatever the gradient's scale.
DEFAULT_META_LR = 0.01


def map_to_shared_policy(agent_id: Any, episode: Any = None, **kwargs) -> str:
    """Policy mapping: every robot acts with the shared policy."""
    return SHARED_POLICY_ID


class NeighbourPPOConfig(PPOConfig):
    """The settings the four algorithms share; the base of their configs.

    Subclasses say which algorithm of the family they are with the three class attributes
    below (not settings: a config dict cannot change them), and add their own `training()`
    arguments and the start of their mix parameter (`_mix_model_config`).
    """

    # One of `rllib_altruism.mixing.MIXES`.
    advantage_mix: str | None = None
    # Whether the RLModule has the mean-field and global value heads (and the batch the
    # neighbour and global advantages).
    neighbour_value_heads: bool = False
    # Whether the critic also sees the neighbours' mean observation and action (MFPPO).
    critic_sees_neighbours: bool = False

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or NeighbourPPO)

        # Shared settings (documented in `training()`).
        self.neighbour_signal = NEIGHBOUR_SIGNAL_MEAN_FIELD
        self.mean_field_vf_loss_coeff = 1.0
        self.global_vf_loss_coeff = 1.0
        self.meta_step = False
        self.meta_lr = DEFAULT_META_LR
        self.learn_from_done_rows = False
        self.done_row_keep_share = DEFAULT_DONE_ROW_KEEP_SHARE

        self.multi_agent(policies={SHARED_POLICY_ID}, policy_mapping_fn=map_to_shared_policy)
        # The env's episode metrics and alpha / LCF in every result (replace to log other
        # things; chain `NeighbourPPOMetricsCallback` in a list to keep them).
        self.callbacks(NeighbourPPOMetricsCallback)

    @override(PPOConfig)
    def get_rollout_fragment_length(self, worker_index: int = 0) -> int:
        """RLlib's "auto" fragment length, capped at `MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH`.

        RLlib 2.60's MultiAgentEnvRunner numpy-izes every episode finished so far in a
        `sample()` call on every env step, so a call's cost grows with the square of its
        finished episodes: once a policy solves a pair in ~15 steps, one 4000-step call holds
        ~250 episodes and sampling slows to a crawl. Capped fragments keep that term
        negligible; RLlib still samples until the train batch is full. An explicit
        ``rollout_fragment_length`` is used as given.
        """
        length = super().get_rollout_fragment_length(worker_index)
        if self.rollout_fragment_length == "auto":
            return min(length, MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH)
        return length

    @override(PPOConfig)
    def training(
        self,
        *,
        neighbour_signal: str | None = NotProvided,
        mean_field_vf_loss_coeff: float | None = NotProvided,
        global_vf_loss_coeff: float | None = NotProvided,
        meta_step: bool | None = NotProvided,
        meta_lr: float | None = NotProvided,
        learn_from_done_rows: bool | None = NotProvided,
        done_row_keep_share: float | None = NotProvided,
        **kwargs,
    ) -> NeighbourPPOConfig:
        """Sets the training settings; PPO's own arguments pass through unchanged.

        Args:
            neighbour_signal: The stream the mix weighs against the robot's own:
                ``"mean_field"`` (eq. (2), the mean reward of the robot's neighbours) or
                ``"global"`` (the mean reward of all robots). Read by the mixes that use a
                neighbour signal (AltruismPPO, CoPO).
            mean_field_vf_loss_coeff: Weight (>= 0) of the mean-field value head's loss.
            global_vf_loss_coeff: Weight (>= 0) of the global value head's loss.
            meta_step: If True, after each PPO update one first-order meta-gradient step moves
                the mix's parameter (AltruismPPO's alpha, CoPO's LCF) toward a higher global
                return (eq. (4)); if False it stays fixed (the setting for Tune's
                population-based outer loop, which sets alpha itself). Needs the global value
                head, so IPPO and MFPPO refuse it.
            meta_lr: Learning rate (> 0) of the meta step's Adam optimiser.
            learn_from_done_rows: If False (default), the rows of a robot that was done
                before the step (the env ignored its action) leave the policy loss, the
                advantage standardisation and the meta step, and all but
                `done_row_keep_share` of them leave the train batch; they still train the
                value heads (`rllib_altruism.connectors.neighbour_advantages` says why). If
                True, every row trains the policy, as in plain PPO (for ablations).
            done_row_keep_share: Share in [0, 1] of the done rows kept, drawn at random each
                iteration, to train the value heads (1 keeps all; ignored with
                ``learn_from_done_rows=True``).

        Returns:
            This config.
        """
        super().training(**kwargs)
        self._set_provided(
            neighbour_signal=neighbour_signal,
            mean_field_vf_loss_coeff=mean_field_vf_loss_coeff,
            global_vf_loss_coeff=global_vf_loss_coeff,
            meta_step=meta_step,
            meta_lr=meta_lr,
            learn_from_done_rows=learn_from_done_rows,
            done_row_keep_share=done_row_keep_share,
        )
        return self

    def _set_provided(self, **settings: Any) -> None:
        """Sets each setting that is not `NotProvided` (the body of every builder here)."""
        for name, value in settings.items():
            if value is not NotProvided:
                setattr(self, name, value)

    @property
    def num_robots(self) -> int:
        """N: the number of robots (the size of the alpha vector), from ``env_config``."""
        return int((self.env_config or {}).get("num_modules", DEFAULT_NUM_ROBOTS))

    @override(PPOConfig)
    def validate(self) -> None:
        super().validate()
        if self.advantage_mix not in MIXES:
            raise ValueError(
                f"{type(self).__name__} sets advantage_mix {self.advantage_mix!r}, not one of "
                f"{MIXES}: use AltruismPPOConfig, IPPOConfig, MFPPOConfig or CoPOConfig"
            )
        if self.neighbour_signal not in NEIGHBOUR_SIGNALS:
            raise ValueError(
                f"neighbour_signal {self.neighbour_signal!r} is not one of {NEIGHBOUR_SIGNALS}"
            )
        for name in ("mean_field_vf_loss_coeff", "global_vf_loss_coeff"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        if not isinstance(self.meta_lr, (int, float)) or self.meta_lr <= 0:
            raise ValueError(f"meta_lr must be a number > 0, got {self.meta_lr!r}")
        if not isinstance(self.learn_from_done_rows, bool):
            raise ValueError(
                f"learn_from_done_rows must be True or False, got {self.learn_from_done_rows!r}"
            )
        share = self.done_row_keep_share
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise ValueError(f"done_row_keep_share must be a number in [0, 1], got {share!r}")
        for key in STATEFUL_MODEL_KEYS:
            if self.model_config.get(key):
                raise ValueError(
                    f"model_config {key}={self.model_config[key]!r}: the neighbour advantage "
                    "piece computes its value streams for stateless RLModules only"
                )
        if self.meta_step and not self.neighbour_value_heads:
            raise ValueError(
                f"meta_step=True needs the global value head, which {type(self).__name__} "
                "does not build"
            )
        if self.meta_step and self.num_learners > 1:
            # Each Learner would step alpha on its own shard of the batch and the copies
            # would drift apart: alpha is a buffer, not a gradient-synchronised parameter.
            raise ValueError(
                f"meta_step=True supports one Learner, got num_learners={self.num_learners}"
            )
        if self.critic_sees_neighbours and self.model_config.get("vf_share_layers"):
            raise ValueError("a neighbour-aware critic needs vf_share_layers=False, got True")

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from rllib_altruism.rl_module import NeighbourPPOTorchRLModule

        return RLModuleSpec(module_class=NeighbourPPOTorchRLModule)

    @override(PPOConfig)
    def get_default_learner_class(self):
        from rllib_altruism.torch.learner import NeighbourPPOTorchLearner

        return NeighbourPPOTorchLearner

    @property
    @override(PPOConfig)
    def _model_config_auto_includes(self) -> dict[str, Any]:
        # The RLModule's share of the config: the number of robots, which heads to build,
        # the start of the mix parameter.
        return (
            super()._model_config_auto_includes
            | {
                MODEL_NUM_ROBOTS: self.num_robots,
                MODEL_NEIGHBOUR_VALUE_HEADS: self.neighbour_value_heads,
                MODEL_CRITIC_SEES_NEIGHBOURS: self.critic_sees_neighbours,
            }
            | self._mix_model_config()
        )

    def _mix_model_config(self) -> dict[str, Any]:
        """The ``model_config`` entries that start the mix's parameter (none here)."""
        return {}


class NeighbourPPO(PPO):
    """PPO's training step; the differences live in the learner, connectors and RLModule."""

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return NeighbourPPOConfig()
