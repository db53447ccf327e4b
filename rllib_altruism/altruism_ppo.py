"""AltruismPPO (the paper's "Altruism PPO"; never "APPO", which in RLlib is Asynchronous PPO).

PPO with one policy shared by all robot modules whose surrogate uses the altruism advantage of
eq. (3), ``A_AS = A_i + alpha_i * A_MF``: ``A_i`` is the GAE advantage of module i's own reward
(eq. (1)), ``A_MF`` the GAE advantage of its mean-field reward (mean reward of its neighbours,
from the env's infos) with its own value head, and ``alpha_i`` in (-1, 1) the module's
personalised altruism factor. A third value head learns the global reward (eq. (4)); its
advantage drives the optional first-order meta step on alpha after each PPO update.

The pieces (see each module):

* `rllib_altruism.connectors`: infos -> columns, then A_MF / A_G / mixed advantage after
  RLlib's GAE piece;
* `rllib_altruism.mixing`: the advantage mix, the only place where the algorithms differ;
* `rllib_altruism.rl_module.AltruismTorchRLModule`: the extra heads and alpha in the state;
* `rllib_altruism.learner` / `rllib_altruism.torch.learner`: pipeline wiring, extra value
  losses, the meta step.

IPPO, MFPPO and CoPO (`rllib_altruism.baselines`) are this config with another mix.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from rllib_altruism.callbacks import AltruismMetricsCallback
from rllib_altruism.connectors.altruism_advantages import SIGNAL_GLOBAL, SIGNAL_MEAN_FIELD
from rllib_altruism.connectors.neighbour_signals import robot_module_index
from rllib_altruism.mixing import MIX_ALTRUISM, MIXES
from rllib_altruism.rl_module import (
    DEFAULT_NUM_ROBOT_MODULES,
    MODEL_CRITIC_SEES_NEIGHBOURS,
    MODEL_INITIAL_ALPHA,
    MODEL_INITIAL_LCF_MEAN,
    MODEL_INITIAL_LCF_STD,
    MODEL_NEIGHBOUR_VALUE_HEADS,
    MODEL_NUM_ROBOT_MODULES,
)

# The one policy all robot modules share. Not RLlib's DEFAULT_POLICY_ID: with that single ID
# RLlib treats the setup as single-agent and skips its multi-agent connector pieces.
SHARED_POLICY_ID = "shared_policy"

# R^MF: mean reward of the module's neighbours; or the mean reward of all modules.
NEIGHBOUR_SIGNAL_MEAN_FIELD = SIGNAL_MEAN_FIELD
NEIGHBOUR_SIGNAL_GLOBAL = SIGNAL_GLOBAL
NEIGHBOUR_SIGNALS = (NEIGHBOUR_SIGNAL_MEAN_FIELD, NEIGHBOUR_SIGNAL_GLOBAL)

# Half-way altruistic: each module weighs its neighbours' progress half as much as its own.
DEFAULT_INITIAL_ALPHA = 0.5
# Strictly inside (-1, 1) with a margin, so a meta step can never reach pure (anti-)altruism.
DEFAULT_ALPHA_BOUNDS = (-0.95, 0.95)
MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH = 200
# model_config switches that make RLlib's default module stateful (recurrent).
STATEFUL_MODEL_KEYS = ("use_lstm", "use_attention")
# One Adam step per training iteration; Adam makes the step ~lr whatever the gradient's scale.
DEFAULT_META_LR = 0.01


def map_to_shared_policy(agent_id: Any, episode: Any = None, **kwargs) -> str:
    """Policy mapping: every robot module acts with the shared policy."""
    return SHARED_POLICY_ID


class AltruismPPOConfig(PPOConfig):
    """Configuration of AltruismPPO; also the base of the IPPO, MFPPO and CoPO configs.

    .. code-block:: python

        import rllib_altruism
        from rllib_altruism import AltruismPPOConfig

        config = (
            AltruismPPOConfig()
            .environment("FreeformReconfig-v0", env_config={"num_modules": 12})
            .training(initial_alpha={0: 0.0, 5: 0.8}, meta_step=True)
        )
        algo = config.build_algo()
        algo.train()
    """

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or AltruismPPO)

        # Which algorithm of the family this is; subclasses change these, users do not.
        self.advantage_mix = MIX_ALTRUISM
        self.neighbour_value_heads = True
        self.critic_sees_neighbours = False

        # AltruismPPO settings (documented in `training()`).
        self.initial_alpha = DEFAULT_INITIAL_ALPHA
        self.alpha_bounds = DEFAULT_ALPHA_BOUNDS
        self.neighbour_signal = NEIGHBOUR_SIGNAL_MEAN_FIELD
        self.mean_field_vf_loss_coeff = 1.0
        self.global_vf_loss_coeff = 1.0
        self.meta_step = False
        self.meta_lr = DEFAULT_META_LR
        # CoPO's LCF distribution; only CoPO's mix reads them, but they live in the same
        # module state as alpha, so they are declared once here.
        self.initial_lcf_mean = 0.0
        self.initial_lcf_std = 0.1

        self.multi_agent(policies={SHARED_POLICY_ID}, policy_mapping_fn=map_to_shared_policy)
        # The env's episode metrics and alpha in every result (replace to log other things;
        # chain `AltruismMetricsCallback` in a list to keep them).
        self.callbacks(AltruismMetricsCallback)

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
        initial_alpha: float | Mapping[int | str, float] | None = NotProvided,
        alpha_bounds: tuple[float, float] | None = NotProvided,
        neighbour_signal: str | None = NotProvided,
        mean_field_vf_loss_coeff: float | None = NotProvided,
        global_vf_loss_coeff: float | None = NotProvided,
        meta_step: bool | None = NotProvided,
        meta_lr: float | None = NotProvided,
        **kwargs,
    ) -> AltruismPPOConfig:
        """Sets the training settings; PPO's own arguments pass through unchanged.

        Args:
            initial_alpha: The altruism factor each robot module starts with: one number for
                all, or a dict from module id (``7`` or ``"module_7"``) to alpha, the modules
                left out taking `DEFAULT_INITIAL_ALPHA`. Each in `alpha_bounds`.
            alpha_bounds: ``(low, high)`` with ``-1 < low <= high < 1``: the meta step keeps
                every alpha inside.
            neighbour_signal: The stream that alpha weighs: ``"mean_field"`` (eq. (2), the
                mean reward of the module's neighbours) or ``"global"`` (the mean reward of all
                modules).
            mean_field_vf_loss_coeff: Weight (>= 0) of the mean-field value head's loss.
            global_vf_loss_coeff: Weight (>= 0) of the global value head's loss.
            meta_step: If True, after each PPO update one first-order meta-gradient step moves
                alpha toward a higher global return (eq. (4)); if False alpha stays fixed
                (the setting for Tune's population-based outer loop, which sets alpha
                itself).
            meta_lr: Learning rate (> 0) of the meta step's Adam optimiser.

        Returns:
            This config.
        """
        super().training(**kwargs)
        if initial_alpha is not NotProvided:
            self.initial_alpha = initial_alpha
        if alpha_bounds is not NotProvided:
            self.alpha_bounds = alpha_bounds
        if neighbour_signal is not NotProvided:
            self.neighbour_signal = neighbour_signal
        if mean_field_vf_loss_coeff is not NotProvided:
            self.mean_field_vf_loss_coeff = mean_field_vf_loss_coeff
        if global_vf_loss_coeff is not NotProvided:
            self.global_vf_loss_coeff = global_vf_loss_coeff
        if meta_step is not NotProvided:
            self.meta_step = meta_step
        if meta_lr is not NotProvided:
            self.meta_lr = meta_lr
        return self

    @property
    def num_robot_modules(self) -> int:
        """N: the size of the alpha vector, from ``env_config["num_modules"]``."""
        return int((self.env_config or {}).get("num_modules", DEFAULT_NUM_ROBOT_MODULES))

    def initial_alpha_vector(self) -> list[float]:
        """`initial_alpha` as one value per robot module id 0..N-1 (validated)."""
        count = self.num_robot_modules
        if not isinstance(self.initial_alpha, Mapping):
            return [float(self.initial_alpha)] * count
        alpha = [DEFAULT_INITIAL_ALPHA] * count
        for key, value in self.initial_alpha.items():
            index = key if isinstance(key, int) else robot_module_index(key)
            if not 0 <= index < count:
                raise ValueError(
                    f"initial_alpha names module id {key!r}, but the env has {count} modules "
                    f"(ids 0..{count - 1})"
                )
            alpha[index] = float(value)
        return alpha

    @override(PPOConfig)
    def validate(self) -> None:
        super().validate()
        if self.advantage_mix not in MIXES:
            raise ValueError(f"advantage_mix {self.advantage_mix!r} is not one of {MIXES}")
        low, high = self._validated_alpha_bounds()
        for index, alpha in enumerate(self.initial_alpha_vector()):
            if not -1.0 < alpha < 1.0:
                raise ValueError(f"initial_alpha {alpha!r} of module {index} is outside (-1, 1)")
            if not low <= alpha <= high:
                raise ValueError(
                    f"initial_alpha {alpha!r} of module {index} is outside alpha_bounds "
                    f"{self.alpha_bounds!r}"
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
        for key in STATEFUL_MODEL_KEYS:
            if self.model_config.get(key):
                raise ValueError(
                    f"model_config {key}={self.model_config[key]!r}: the altruism advantage "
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

    def _validated_alpha_bounds(self) -> tuple[float, float]:
        bounds = self.alpha_bounds
        try:
            low, high = (float(b) for b in bounds)
        except (TypeError, ValueError) as err:
            raise ValueError(f"alpha_bounds must be (low, high), got {bounds!r}") from err
        if not -1.0 < low <= high < 1.0:
            raise ValueError(f"alpha_bounds {bounds!r} must satisfy -1 < low <= high < 1")
        return low, high

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from rllib_altruism.rl_module import AltruismTorchRLModule

        return RLModuleSpec(module_class=AltruismTorchRLModule)

    @override(PPOConfig)
    def get_default_learner_class(self):
        from rllib_altruism.torch.learner import AltruismTorchLearner

        return AltruismTorchLearner

    @property
    @override(PPOConfig)
    def _model_config_auto_includes(self) -> dict[str, Any]:
        # The module's share of the config: alpha's size and start, which heads to build.
        return super()._model_config_auto_includes | {
            MODEL_NUM_ROBOT_MODULES: self.num_robot_modules,
            MODEL_INITIAL_ALPHA: self.initial_alpha_vector(),
            MODEL_NEIGHBOUR_VALUE_HEADS: self.neighbour_value_heads,
            MODEL_CRITIC_SEES_NEIGHBOURS: self.critic_sees_neighbours,
            MODEL_INITIAL_LCF_MEAN: self.initial_lcf_mean,
            MODEL_INITIAL_LCF_STD: self.initial_lcf_std,
        }


class AltruismPPO(PPO):
    """PPO's training step; the differences live in the learner, connectors and module.

    `get_alpha` / `set_alpha` read and overwrite the altruism factors of a running algorithm
    (for an outer loop such as Tune's population-based training, which must change alpha
    after restoring a checkpoint: the restored module state would override `initial_alpha`).
    """

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return AltruismPPOConfig()

    @override(PPO)
    def restore_from_path(self, path, *args, **kwargs) -> None:
        super().restore_from_path(path, *args, **kwargs)
        # RLlib's own post-restore weight sync to remote EnvRunners is fire-and-forget and
        # can be dropped while an earlier sync is still in flight; push the restored alpha
        # with a blocking call so the next episodes are sampled with it.
        if self.learner_group is not None:
            self._set_alpha_everywhere(self.get_alpha())

    def get_alpha(self) -> np.ndarray:
        """The shared policy's alpha vector (indexed by robot module id), from the Learner."""
        results = self.learner_group.foreach_learner(
            lambda learner: learner.module[SHARED_POLICY_ID].unwrapped().get_alpha()
        )
        return next(iter(results)).get()

    def set_alpha(self, alpha: float | Mapping[int | str, float] | Any) -> None:
        """Overwrites alpha on every Learner and every EnvRunner at once.

        Args:
            alpha: One number for all modules, a dict from module id to alpha (the others
                keep theirs), or a sequence of N values. Each must lie in `alpha_bounds`.
        """
        current = self.get_alpha()
        if isinstance(alpha, Mapping):
            vector = current.copy()
            for key, value in alpha.items():
                index = key if isinstance(key, int) else robot_module_index(key)
                if not 0 <= index < len(vector):
                    raise ValueError(f"alpha names unknown module id {key!r}")
                vector[index] = value
        else:
            vector = np.broadcast_to(np.asarray(alpha, dtype=np.float32), current.shape)
        low, high = self.config.alpha_bounds
        if np.any(vector < low) or np.any(vector > high):
            raise ValueError(f"alpha {vector.tolist()!r} is outside alpha_bounds {(low, high)!r}")
        self._set_alpha_everywhere(np.array(vector, dtype=np.float32))

    def _set_alpha_everywhere(self, vector: np.ndarray) -> None:
        self.learner_group.foreach_learner(
            lambda learner: learner.module[SHARED_POLICY_ID].unwrapped().set_alpha(vector)
        )
        # Straight to the EnvRunners' modules: a weight sync would skip them, because they
        # only accept weights newer (by update count) than the ones they hold.
        for group in (self.env_runner_group, getattr(self, "eval_env_runner_group", None)):
            if group is not None:
                group.foreach_env_runner(
                    lambda runner: _set_env_runner_alpha(runner, vector), local_env_runner=True
                )


def _set_env_runner_alpha(env_runner: Any, alpha: np.ndarray) -> None:
    # A local EnvRunner beside remote ones may hold no module at all.
    if getattr(env_runner, "module", None) is not None:
        env_runner.module[SHARED_POLICY_ID].unwrapped().set_alpha(alpha)
