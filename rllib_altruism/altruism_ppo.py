"""AltruismPPO (the paper's "Altruism PPO"; never "APPO", which in RLlib is Asynchronous PPO).

NeighbourPPO (`rllib_altruism.neighbour_ppo`) with the altruism advantage of eq. (3),
``A_AS = A_i + alpha_i * A_MF``: ``A_i`` is the GAE advantage of robot i's own reward
(eq. (1)), ``A_MF`` the GAE advantage of its mean-field reward (mean reward of its neighbours,
from the env's infos) with its own value head, and ``alpha_i`` in (-1, 1) the robot's
personalised altruism factor. A third value head learns the global reward (eq. (4)); its
advantage drives the optional first-order meta step on alpha after each PPO update.

``alpha_sharing`` says what the meta step personalises: ``"personal"`` (the paper's
AltruismPPO, the default) steps each robot's alpha_i along its own meta-gradient;
``"shared"`` steps every alpha along the mean of the robots' meta-gradients, so all robots
keep one common alpha (an ablation: the meta-learned altruism without personalisation).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.utils.annotations import override

from rllib_altruism.connectors.neighbour_signals import robot_index
from rllib_altruism.mixing import ALPHA_PERSONAL, ALPHA_SHARED, ALPHA_SHARINGS, MIX_ALTRUISM
from rllib_altruism.neighbour_ppo import NeighbourPPO, NeighbourPPOConfig
from rllib_altruism.rl_module import MODEL_INITIAL_ALPHA

# Half-way altruistic: each robot weighs its neighbours' progress half as much as its own.
DEFAULT_INITIAL_ALPHA = 0.5
# Strictly inside (-1, 1) with a margin, so a meta step can never reach pure (anti-)altruism.
DEFAULT_ALPHA_BOUNDS = (-0.95, 0.95)


class AltruismPPOConfig(NeighbourPPOConfig):
    """Configuration of AltruismPPO.

    .. code-block:: python

        import rllib_altruism
        from rllib_altruism import AltruismPPOConfig

        config = (
            AltruismPPOConfig()
            .environment("FreeformReconfig-v1", env_config={"num_modules": 12})
            .training(initial_alpha={0: 0.0, 5: 0.8}, meta_step=True)
        )
        algo = config.build_algo()
        algo.train()
    """

    advantage_mix = MIX_ALTRUISM
    neighbour_value_heads = True

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or AltruismPPO)
        # AltruismPPO's settings (documented in `training()`).
        self.initial_alpha = DEFAULT_INITIAL_ALPHA
        self.alpha_bounds = DEFAULT_ALPHA_BOUNDS
        self.alpha_in_observation = False
        self.alpha_sharing = ALPHA_PERSONAL

    @override(NeighbourPPOConfig)
    def training(
        self,
        *,
        initial_alpha: float | Mapping[int | str, float] | None = NotProvided,
        alpha_bounds: tuple[float, float] | None = NotProvided,
        alpha_in_observation: bool | None = NotProvided,
        alpha_sharing: str | None = NotProvided,
        **kwargs,
    ) -> AltruismPPOConfig:
        """Sets the training settings; NeighbourPPO's and PPO's arguments pass through.

        Args:
            initial_alpha: The altruism factor each robot starts with: one number for all, or
                a dict from robot id (``7``, or its agent id ``"module_7"``) to alpha, the
                robots left out taking `DEFAULT_INITIAL_ALPHA`. Each in `alpha_bounds`.
            alpha_bounds: ``(low, high)`` with ``-1 < low <= high < 1``: the meta step keeps
                every alpha inside.
            alpha_in_observation: If True, each robot's observation gets its alpha_i appended
                (`rllib_altruism.connectors.alpha_observation`, an env-to-module piece; the
                env's spaces stay as they are), so the shared policy can act on it. Off by
                default.
            alpha_sharing: ``"personal"`` (default, the paper's): the meta step moves each
                robot's alpha_i along its own meta-gradient, so robots in different roles
                can learn different altruism. ``"shared"``: every alpha moves along the mean
                of the robots' meta-gradients (the meta objective's derivative in one alpha
                common to all robots, over N), so all alphas stay equal; `initial_alpha`
                must then be one value for all robots. It separates personalisation from
                meta-learned altruism as such (`benchmarks/meta_alpha.py`,
                ``gradient_shared``). Tune's population loop perturbs each robot's alpha
                on its own and refuses it.

        Returns:
            This config.
        """
        super().training(**kwargs)
        self._set_provided(
            initial_alpha=initial_alpha,
            alpha_bounds=alpha_bounds,
            alpha_in_observation=alpha_in_observation,
            alpha_sharing=alpha_sharing,
        )
        return self

    def initial_alpha_vector(self) -> list[float]:
        """`initial_alpha` as one value per robot id 0..N-1 (validated)."""
        count = self.num_robots
        if not isinstance(self.initial_alpha, Mapping):
            return [float(self.initial_alpha)] * count
        alpha = [DEFAULT_INITIAL_ALPHA] * count
        for key, value in self.initial_alpha.items():
            index = key if isinstance(key, int) else robot_index(key)
            if not 0 <= index < count:
                raise ValueError(
                    f"initial_alpha names robot id {key!r}, but the env has {count} robots "
                    f"(ids 0..{count - 1})"
                )
            alpha[index] = float(value)
        return alpha

    @override(NeighbourPPOConfig)
    def validate(self) -> None:
        super().validate()
        low, high = self._validated_alpha_bounds()
        if not isinstance(self.alpha_in_observation, bool):
            raise ValueError(
                f"alpha_in_observation must be True or False, got {self.alpha_in_observation!r}"
            )
        if self.alpha_sharing not in ALPHA_SHARINGS:
            raise ValueError(
                f"alpha_sharing must be one of {ALPHA_SHARINGS}, got {self.alpha_sharing!r}"
            )
        initial = self.initial_alpha_vector()
        if self.alpha_sharing == ALPHA_SHARED and len(set(initial)) > 1:
            raise ValueError(
                f"alpha_sharing='shared' keeps one alpha for all robots, but initial_alpha "
                f"{self.initial_alpha!r} gives them different ones"
            )
        for index, alpha in enumerate(initial):
            if not -1.0 < alpha < 1.0:
                raise ValueError(f"initial_alpha {alpha!r} of robot {index} is outside (-1, 1)")
            if not low <= alpha <= high:
                raise ValueError(
                    f"initial_alpha {alpha!r} of robot {index} is outside alpha_bounds "
                    f"{self.alpha_bounds!r}"
                )

    @override(NeighbourPPOConfig)
    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        if self.alpha_in_observation:
            from rllib_altruism.connectors.alpha_observation import AppendAlphaToObservation
            from rllib_altruism.connectors.observation_batch import LatestObservationsToBatch

            pipeline.insert_before(LatestObservationsToBatch, AppendAlphaToObservation())
        return pipeline

    def _validated_alpha_bounds(self) -> tuple[float, float]:
        bounds = self.alpha_bounds
        try:
            low, high = (float(b) for b in bounds)
        except (TypeError, ValueError) as err:
            raise ValueError(f"alpha_bounds must be (low, high), got {bounds!r}") from err
        if not -1.0 < low <= high < 1.0:
            raise ValueError(f"alpha_bounds {bounds!r} must satisfy -1 < low <= high < 1")
        return low, high

    @override(NeighbourPPOConfig)
    def _mix_model_config(self) -> dict[str, Any]:
        return {MODEL_INITIAL_ALPHA: self.initial_alpha_vector()}


class AltruismPPO(NeighbourPPO):
    """NeighbourPPO with the altruism mix; reads and writes alpha on a running algorithm.

    `get_alpha` / `set_alpha` read and overwrite the altruism factors of a running algorithm
    (for an outer loop such as Tune's population-based training, which must change alpha
    after restoring a checkpoint: the restored module state would override `initial_alpha`).
    """

    @classmethod
    @override(NeighbourPPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return AltruismPPOConfig()

    @override(NeighbourPPO)
    def restore_from_path(self, path, *args, **kwargs) -> None:
        super().restore_from_path(path, *args, **kwargs)
        # RLlib's own post-restore weight sync to remote EnvRunners is fire-and-forget and
        # can be dropped while an earlier sync is still in flight; push the restored alpha
        # with a blocking call so the next episodes are sampled with it.
        if self.learner_group is not None:
            self._set_alpha_everywhere(self.get_alpha())

    def get_alpha(self) -> np.ndarray:
        """The shared policy's alpha vector (indexed by robot id), from the Learner."""
        module_id = self.config.module_id
        results = self.learner_group.foreach_learner(
            lambda learner: learner.module[module_id].unwrapped().get_alpha()
        )
        return next(iter(results)).get()

    def set_alpha(self, alpha: float | Mapping[int | str, float] | Any) -> None:
        """Overwrites alpha on every Learner and every EnvRunner at once.

        Args:
            alpha: One number for all robots, a dict from robot id to alpha (the others
                keep theirs), or a sequence of N values. Each must lie in `alpha_bounds`;
                with ``alpha_sharing="shared"`` all must be equal.
        """
        current = self.get_alpha()
        if isinstance(alpha, Mapping):
            vector = current.copy()
            for key, value in alpha.items():
                index = key if isinstance(key, int) else robot_index(key)
                if not 0 <= index < len(vector):
                    raise ValueError(f"alpha names unknown robot id {key!r}")
                vector[index] = value
        else:
            vector = np.broadcast_to(np.asarray(alpha, dtype=np.float32), current.shape)
        low, high = self.config.alpha_bounds
        if np.any(vector < low) or np.any(vector > high):
            raise ValueError(f"alpha {vector.tolist()!r} is outside alpha_bounds {(low, high)!r}")
        if self.config.alpha_sharing == ALPHA_SHARED and np.ptp(vector) > 0:
            raise ValueError(
                f"alpha {np.asarray(vector).tolist()!r} differs between robots, but "
                "alpha_sharing='shared' keeps one alpha for all"
            )
        self._set_alpha_everywhere(np.array(vector, dtype=np.float32))

    def _set_alpha_everywhere(self, vector: np.ndarray) -> None:
        self.foreach_policy_module(lambda module: module.set_alpha(vector))
