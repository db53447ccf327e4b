"""Learner connector piece, in place of RLlib's GAE piece: the advantages of all reward
streams, the mixed advantage the PPO loss uses, and the rows the update learns from.

Order of operations per RLModule in the batch (one shared policy, so normally one):

1. One no-grad pass of the critic encoder and all value heads (own, mean-field, global), on
   every row including the bootstrap row `AddOneTsToEpisodesAndTruncate` appends to each
   chunk. This piece replaces RLlib's `GeneralAdvantageEstimation` (which would run its own
   pass of the own head first) so the critic runs once.
2. GAE on each stream with its head: own reward -> raw ``A_i`` and PPO's value targets;
   mean-field reward -> raw ``A_MF`` and targets; global reward -> ``A_G`` and targets. Same
   gamma, lambda and episode-boundary convention for all (RLlib's `compute_value_targets`,
   with the terminated / truncated flags `AddOneTsToEpisodesAndTruncate` places on each chunk's
   last real step, so a chunk cut mid-episode bootstraps from the value of its appended row).
   Every real row's reward is in the returns, done rows' included: what happens after a robot
   is done (the time penalty, bonds its neighbours form with it, its neighbours' progress) is
   part of the return of the actions that got it there.
3. Mix the raw advantages per row (`rllib_altruism.mixing`): with the row's robot's alpha
   (AltruismPPO), or with the row's LCF (CoPO), read from the row's observation, where the
   env-to-module piece `AppendLCFToObservation` put the LCF the robot drew for its episode and
   acted on (`rllib_altruism.connectors.lcf_observation`); it is also written as
   `LCF_RADIANS` for the meta step.
4. Standardise the mix once, over the rows that *acted* (loss-mask rows whose robot was not
   done before the step, read from the observation's done flag): this is where PPO's advantage
   standardisation happens for all four algorithms (``Postprocessing.ADVANTAGES``). ``A_G`` is
   standardised the same way (meta steps only). A done robot holds still whatever it is told,
   so its row's advantage says nothing about its action: it must neither enter the policy
   gradient (the loss reads `ACTED`) nor move the statistics the acting rows are scaled by.
5. Drop rows the update does not need: the bootstrap rows (their values were used in step 2)
   and all but a random ``done_row_keep_share`` of the done rows. Done rows still train the
   value heads: their values are the bootstrap of every arrival step and enter the GAE sums of
   the acting rows before them, and the rewards after a robot is done are real returns the
   heads must predict. A uniform subsample of them leaves each head's regression target (the
   conditional mean return of a state) unchanged, and done states (a robot standing still on
   its slot) vary little, so a quarter of them teaches the heads what all of them would, at a
   fraction of the learner's time.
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

from rllib_altruism.connectors.columns import (
    ACTED,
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
from rllib_altruism.connectors.lcf_observation import LCF_BOUNDS, LCF_OBSERVATION_INDEX
from rllib_altruism.mixing import (
    MIX_ALTRUISM,
    MIX_COORDINATED,
    mix_advantages,
    standardise,
    uses_neighbour_advantage,
)
from rllib_altruism.rl_module import VALUE_GLOBAL, VALUE_MEAN_FIELD, VALUE_OWN

torch, _ = try_import_torch()

# Values of `neighbour_signal`: which neighbour reward the mixed advantage reads.
SIGNAL_MEAN_FIELD = "mean_field"
SIGNAL_GLOBAL = "global"

# The share of done rows kept for the value heads by default (see step 5 above).
DEFAULT_DONE_ROW_KEEP_SHARE = 0.25


class NeighbourAdvantages(ConnectorV2):
    """GAE of all streams, the mixed standardised advantage, `ACTED`, and the row selection."""

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        gamma: float,
        lambda_: float,
        mix: str,
        neighbour_signal: str = "mean_field",
        done_flag_index: int | None = None,
        done_row_keep_share: float = 1.0,
        lcf_observation_index: int = LCF_OBSERVATION_INDEX,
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
            done_flag_index: Index of the "done before this step" flag in the observation
                (`columns.OBS_DONE_INDEX` for freeform_reconfig); rows with the flag set did
                not act. None: every row acted (learn from all rows, as plain PPO does).
            done_row_keep_share: Share in [0, 1] of the done rows kept (drawn at random) for
                the value heads; the others leave the batch.
            lcf_observation_index: Index of the LCF (CoPO's phi, units of pi/2) in the
                observation: the entry `AppendLCFToObservation` appends (the last). Read by
                the ``coordinated`` mix only.
            seed: Seed of the done-row subsample.
        """
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.gamma = gamma
        self.lambda_ = lambda_
        self.mix = mix
        if neighbour_signal not in (SIGNAL_MEAN_FIELD, SIGNAL_GLOBAL):
            raise ValueError(f"unknown neighbour_signal {neighbour_signal!r}")
        if not 0.0 <= done_row_keep_share <= 1.0:
            raise ValueError(f"done_row_keep_share must lie in [0, 1], got {done_row_keep_share!r}")
        self.neighbour_signal = neighbour_signal
        self.done_flag_index = done_flag_index
        self.done_row_keep_share = float(done_row_keep_share)
        self.lcf_observation_index = lcf_observation_index
        self._keep_rng = np.random.default_rng(None if seed is None else seed + 1)

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch: dict[str, Any], episodes: list, **kwargs) -> Any:
        for module_id, module_batch in batch.items():
            module = rl_module[module_id].unwrapped()
            if module.is_stateful():
                # NeighbourPPOConfig.validate() refuses recurrent model configs; a custom
                # stateful RLModule gets here
                raise ValueError(
                    f"RLModule {module_id!r} is stateful; the neighbour advantage piece "
                    "supports stateless RLModules only"
                )
            results = self.compute_module_advantages(module, module_batch)
            keep = results.pop("_keep")
            device = module_batch[Columns.OBS].device
            index = torch.from_numpy(np.flatnonzero(keep)).to(device)
            for key, value in list(module_batch.items()):
                if isinstance(value, torch.Tensor) and value.shape[:1] == keep.shape:
                    module_batch[key] = value.index_select(0, index)
            module_batch.update(
                {k: torch.from_numpy(v[keep]).to(device) for k, v in results.items()}
            )
        return batch

    def acted_rows(self, observations: np.ndarray) -> np.ndarray:
        """Rows whose robot was not done before the step (its action had an effect)."""
        if self.done_flag_index is None:
            return np.ones(len(observations), dtype=bool)
        return observations[:, self.done_flag_index] < 0.5

    def compute_module_advantages(
        self, module, module_batch: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """The numpy maths for one RLModule's rows (see the module docstring for the order).

        Returns:
            The new columns over all rows of `module_batch`, and under ``"_keep"`` the bool
            mask of the rows the train batch keeps.
        """
        with torch.no_grad():
            if hasattr(module, "compute_value_streams"):
                values = convert_to_numpy(module.compute_value_streams(module_batch))
            else:  # any RLModule with RLlib's ValueFunctionAPI: the own stream only
                values = {VALUE_OWN: convert_to_numpy(module.compute_values(module_batch))}

        def column(key: str) -> np.ndarray:
            return convert_to_numpy(module_batch[key])

        num_rows = len(values[VALUE_OWN])
        valid = np.ones(num_rows, dtype=bool)
        if Columns.LOSS_MASK in module_batch:
            valid = column(Columns.LOSS_MASK).astype(bool)
        acted = self.acted_rows(column(Columns.OBS)) & valid
        terminateds = column(Columns.TERMINATEDS).astype(np.float32)
        truncateds = column(Columns.TRUNCATEDS).astype(np.float32)

        streams = [(values[VALUE_OWN], column(Columns.REWARDS))]
        has_neighbour_heads = getattr(module, "has_neighbour_value_heads", False)
        if has_neighbour_heads:
            streams += [
                (values[VALUE_MEAN_FIELD], column(MEAN_FIELD_REWARDS)),
                (values[VALUE_GLOBAL], column(GLOBAL_REWARDS)),
            ]
        targets = value_targets(streams, terminateds, truncateds, self.gamma, self.lambda_)
        (own, own_targets), *neighbour_streams = [
            (stream_targets - stream_values, stream_targets)
            for (stream_values, _), stream_targets in zip(streams, targets, strict=True)
        ]
        results = {OWN_ADVANTAGES: own, Postprocessing.VALUE_TARGETS: own_targets}
        neighbour = None
        if has_neighbour_heads:
            (mean_field, mf_targets), (global_, global_targets) = neighbour_streams
            neighbour = mean_field if self.neighbour_signal == SIGNAL_MEAN_FIELD else global_
            results.update(
                {
                    MEAN_FIELD_ADVANTAGES: mean_field,
                    NEIGHBOUR_ADVANTAGES: neighbour,
                    MEAN_FIELD_VALUE_TARGETS: mf_targets,
                    GLOBAL_ADVANTAGES: standardise(global_, acted),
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
            lcf = self.observed_lcf_radians(column(Columns.OBS))
            results[LCF_RADIANS] = lcf
        mixed = mix_advantages(self.mix, own, neighbour, alpha=alpha, lcf_rad=lcf)
        results[Postprocessing.ADVANTAGES] = standardise(mixed, acted)
        results = {k: np.asarray(v, dtype=np.float32) for k, v in results.items()}
        results[ACTED] = acted
        kept_done = self._keep_rng.random(num_rows) < self.done_row_keep_share
        results["_keep"] = valid & (acted | kept_done)
        return results

    def observed_lcf_radians(self, observations: np.ndarray) -> np.ndarray:
        """Each row's LCF in radians: the phi its observation carries (units of pi/2) * pi/2.

        The phi the robot drew for its episode and acted on (`AppendLCFToObservation`); the
        bootstrap row repeats its chunk's last observation, so it carries the same.
        """
        phi = observations[:, self.lcf_observation_index]
        low, high = LCF_BOUNDS
        if phi.size and not (low <= phi.min() and phi.max() <= high):
            raise ValueError(
                f"LCF entries (observation index {self.lcf_observation_index}) range over "
                f"[{phi.min()}, {phi.max()}], outside [{low}, {high}]: the coordinated mix reads "
                "each row's LCF from the observation, where CoPO's env-to-module piece "
                "AppendLCFToObservation puts it"
            )
        return (phi * (np.pi / 2)).astype(np.float32)


def value_targets(
    streams: list[tuple[np.ndarray, np.ndarray]],
    terminateds: np.ndarray,
    truncateds: np.ndarray,
    gamma: float,
    lambda_: float,
) -> list[np.ndarray]:
    """RLlib's `compute_value_targets` for several ``(values, rewards)`` streams over the same
    rows and flags, with the same result, bit for bit (tested against it).

    RLlib's GAE runs its backward recursion as a Python loop over every row (three passes
    over a batch of some 50k rows: a large share of the learner connector's time). The
    recursion restarts
    after every row whose ``propagate`` flag is 0 (a chunk's end), so the rows fall into
    independent segments; here every segment of every stream runs in step, one array
    operation per position from the segment's end (at most a chunk's length), with RLlib's
    arithmetic in RLlib's order and dtypes. The TD residuals are RLlib's expressions.
    """
    non_terminal = 1.0 - terminateds
    propagate = non_terminal * (1.0 - truncateds)
    num_rows = len(propagate)
    residuals = []
    for values, rewards in streams:
        next_state_values = np.append(values[1:], 0.0)
        residuals.append(rewards + gamma * non_terminal * next_state_values - values)
    if num_rows == 0:
        return [values.astype(np.float32) for values, _ in streams]

    # Segment of each row (a segment ends at a row that does not propagate, or the last row)
    # and its distance from its segment's end, where the backward recursion starts.
    ends = propagate == 0
    ends[-1] = True
    end_rows = np.flatnonzero(ends)
    segment = np.cumsum(ends) - ends
    position = end_rows[segment] - np.arange(num_rows)
    shape = (len(streams), len(end_rows), position.max() + 1)

    dtype = np.result_type(*residuals)
    padded_residuals = np.zeros(shape, dtype=dtype)
    padded_residuals[:, segment, position] = np.stack(residuals)
    padded_propagate = np.zeros(shape[1:], dtype=propagate.dtype)
    padded_propagate[segment, position] = propagate
    coefficient = gamma * lambda_  # RLlib's `gamma * lambda_ * propagate[t] * running`
    running = np.zeros(shape[:2], dtype=dtype)
    padded_advantages = np.zeros(shape, dtype=np.float32)
    for k in range(shape[2]):
        running = padded_residuals[:, :, k] + coefficient * padded_propagate[:, k] * running
        padded_advantages[:, :, k] = running
    advantages = padded_advantages[:, segment, position]
    return [
        (stream_advantages + values).astype(np.float32)
        for stream_advantages, (values, _) in zip(advantages, streams, strict=True)
    ]
