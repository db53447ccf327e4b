"""Learner connector piece, placed after RLlib's GAE piece: the neighbour and global
advantages, and the mixed advantage the PPO loss uses.

Order of operations per RLModule in the batch (one shared policy, so normally one):

1. One no-grad pass of the critic encoder and all value heads (own, mean-field, global).
2. Raw own advantage ``A_i = value_target - V_i``. RLlib's GAE piece has already written the
   own value targets and a *standardised* ``A_i``; the raw one is recovered from the targets
   (same weights, same inputs, so the same V the GAE piece used).
3. GAE on the mean-field reward stream with ``V_MF`` -> raw ``A_MF`` and its value targets;
   GAE on the global reward stream with ``V_G`` -> ``A_G`` and targets. Same gamma, lambda and
   episode-boundary convention as the own stream (RLlib's `compute_value_targets`, with the
   terminated / truncated flags `AddOneTsToEpisodesAndTruncate` placed on each chunk's last
   real step, so a chunk cut mid-episode bootstraps from the value of its appended row).
4. Mix the raw advantages per row (`rllib_altruism.mixing`, the row's robot's alpha or LCF).
5. Standardise the mix once, over the valid (loss-mask) rows: this is where PPO's advantage
   standardisation happens for all four algorithms, and it overwrites
   ``Postprocessing.ADVANTAGES``. ``A_G`` is standardised the same way (meta steps only).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.annotations import override
from ray.rllib.utils.framework import try_import_torch
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.postprocessing.value_predictions import compute_value_targets

from rllib_altruism.connectors.columns import (
    GLOBAL_ADVANTAGES,
    GLOBAL_REWARDS,
    GLOBAL_VALUE_TARGETS,
    LCF_RADIANS,
    MEAN_FIELD_ADVANTAGES,
    MEAN_FIELD_REWARDS,
    MEAN_FIELD_VALUE_TARGETS,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.mixing import (
    MIX_ALTRUISM,
    MIX_COORDINATED,
    mix_advantages,
    standardise,
    uses_neighbour_advantage,
)
from rllib_altruism.rl_module import VALUE_GLOBAL, VALUE_MEAN_FIELD, VALUE_OWN

torch, _ = try_import_torch()

# Values of `neighbour_signal` (the config re-exports them as NEIGHBOUR_SIGNAL_*).
SIGNAL_MEAN_FIELD = "mean_field"
SIGNAL_GLOBAL = "global"


class NeighbourAdvantages(ConnectorV2):
    """Computes A_MF, A_G (with their value targets) and the mixed, standardised advantage."""

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        gamma: float,
        lambda_: float,
        mix: str,
        neighbour_signal: str = "mean_field",
        seed: int | None = None,
        **kwargs,
    ):
        """Initialises the piece.

        Args:
            gamma: Discount factor of all three reward streams.
            lambda_: GAE lambda of all three streams.
            mix: One of `rllib_altruism.mixing.MIXES`.
            neighbour_signal: The stream the mix weighs against the own one: "mean_field"
                (A_MF) or "global" (the raw A_G).
            seed: Seed of the LCF sampler (CoPO only).
        """
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.gamma = gamma
        self.lambda_ = lambda_
        self.mix = mix
        if neighbour_signal not in (SIGNAL_MEAN_FIELD, SIGNAL_GLOBAL):
            raise ValueError(f"unknown neighbour_signal {neighbour_signal!r}")
        self.neighbour_signal = neighbour_signal
        self._lcf_rng = np.random.default_rng(seed)

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch: dict[str, Any], episodes: list, **kwargs) -> Any:
        sa_episodes = list(
            self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False)
        )
        for module_id, module_batch in batch.items():
            module = rl_module[module_id].unwrapped()
            if not hasattr(module, "compute_value_streams"):
                continue
            if module.is_stateful():
                # NeighbourPPOConfig.validate() refuses recurrent model configs; a custom
                # stateful RLModule gets here
                raise ValueError(
                    f"RLModule {module_id!r} is stateful; the neighbour advantage piece "
                    "supports stateless RLModules only"
                )
            episode_lens = [len(e) for e in sa_episodes if e.module_id in (None, module_id)]
            results = self.compute_module_advantages(module, module_batch, episode_lens)
            device = module_batch[Columns.OBS].device
            module_batch.update({k: torch.from_numpy(v).to(device) for k, v in results.items()})
        return batch

    def compute_module_advantages(
        self, module, module_batch: dict[str, Any], episode_lens: list[int]
    ) -> dict[str, np.ndarray]:
        """The numpy maths for one RLModule's rows (see the module docstring for the order)."""
        with torch.no_grad():
            values = convert_to_numpy(module.compute_value_streams(module_batch))

        def column(key: str) -> np.ndarray:
            return convert_to_numpy(module_batch[key])

        valid = None
        if Columns.LOSS_MASK in module_batch:
            valid = column(Columns.LOSS_MASK).astype(bool)
        terminateds = column(Columns.TERMINATEDS).astype(np.float32)
        truncateds = column(Columns.TRUNCATEDS).astype(np.float32)

        def gae(stream_values: np.ndarray, rewards: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            targets = compute_value_targets(
                values=stream_values,
                rewards=rewards,
                terminateds=terminateds,
                truncateds=truncateds,
                gamma=self.gamma,
                lambda_=self.lambda_,
            )
            return targets - stream_values, targets

        own = (column(Postprocessing.VALUE_TARGETS) - values[VALUE_OWN]).astype(np.float32)
        results = {OWN_ADVANTAGES: own}
        neighbour = None
        if module.has_neighbour_value_heads:
            mean_field, mf_targets = gae(values[VALUE_MEAN_FIELD], column(MEAN_FIELD_REWARDS))
            global_, global_targets = gae(values[VALUE_GLOBAL], column(GLOBAL_REWARDS))
            neighbour = mean_field if self.neighbour_signal == SIGNAL_MEAN_FIELD else global_
            results.update(
                {
                    MEAN_FIELD_ADVANTAGES: mean_field,
                    NEIGHBOUR_ADVANTAGES: neighbour,
                    MEAN_FIELD_VALUE_TARGETS: mf_targets,
                    GLOBAL_ADVANTAGES: standardise(global_, valid),
                    GLOBAL_VALUE_TARGETS: global_targets,
                }
            )
        elif uses_neighbour_advantage(self.mix):
            raise ValueError(f"mix {self.mix!r} needs an RLModule built with the neighbour heads")

        alpha = lcf = None
        if self.mix == MIX_ALTRUISM:
            all_alpha = module.get_alpha()
            index = column(ROBOT_INDEX).astype(np.int64)
            if index.size and index.max() >= len(all_alpha):
                raise ValueError(
                    f"robot id {index.max()} has no alpha: the RLModule holds "
                    f"{len(all_alpha)}; set env_config['num_modules'] to the env's size"
                )
            alpha = all_alpha[index]
        elif self.mix == MIX_COORDINATED:
            lcf = self.sample_lcf_radians(module, episode_lens, len(own))
            results[LCF_RADIANS] = lcf
        mixed = mix_advantages(self.mix, own, neighbour, alpha=alpha, lcf_rad=lcf)
        results[Postprocessing.ADVANTAGES] = standardise(mixed, valid).astype(np.float32)
        return {k: np.asarray(v, dtype=np.float32) for k, v in results.items()}

    def sample_lcf_radians(self, module, episode_lens: list[int], num_rows: int) -> np.ndarray:
        """One LCF per (agent, episode chunk), drawn from the RLModule's LCF distribution.

        As in decisionforce/CoPO, the LCF lives in [-1, 1] (units of pi/2) and is drawn once
        per agent and episode; here once per chunk, because the chunk is what the learner sees.
        """
        mean, std = (float(x) for x in module.lcf_mean_std())
        if sum(episode_lens) != num_rows:
            raise ValueError(f"episode lengths {episode_lens} do not cover {num_rows} rows")
        draws = np.clip(self._lcf_rng.normal(mean, std, size=len(episode_lens)), -1.0, 1.0)
        return np.repeat(draws * np.pi / 2, episode_lens).astype(np.float32)


# The name of 0.1.0 (the piece serves all four algorithms); kept for one release.
AltruismAdvantages = NeighbourAdvantages
