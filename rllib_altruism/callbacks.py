"""Episode and altruism metrics, logged through RLlib's MetricsLogger on the EnvRunners.

Per episode (`on_episode_end`), the env's ``episode_metrics`` (written into every agent's last
info) are logged as means over the iteration's episodes, under
``result["env_runners"][<key>]`` with the keys below; so is `GLOBAL_RETURN`, eq. (4) per
episode: the mean over robots of the episode return (the sum of the robots' returns over the
number of robots on the multi-agent path; a slot's return on the vector path, where an episode
is one robot's). It is the population-based outer loop's metric (`rllib_altruism.studies.meta`).

Per iteration (`on_train_result`), `NUM_WORLD_STEPS_SAMPLED_LIFETIME` at the top of the
result: the world steps sampled so far, which mean the same on both sampling paths (RLlib's
``num_env_steps_sampled_lifetime`` counts a vector slot's step, one robot's, as an env step).
``train file``'s progress table and ``compare``'s budget read it.

Per sample call, i.e. per iteration (`on_sample_end`), the altruism factors the EnvRunner's
RLModule holds (AltruismPPO only): mean, std, min, max and one value per robot, under
``result["env_runners"][ALPHA_METRICS_KEY]`` (``robot_<i>``); for CoPO the LCF
distribution's mean and std under ``result["env_runners"][LCF_METRICS_KEY]``. These are the
values the iteration's episodes were collected with (they reach the EnvRunners with the
weights). RLModules without alpha (not `NeighbourPPOTorchRLModule`) log nothing.

Per episode, for CoPO, `LCF_DRAWN_MEAN` under the same key: the mean over the iteration's
finished episodes of the LCF their robots drew (per episode the mean over its robots, one on
the vector path), read from the episode's observations, where CoPO's env-to-module piece
appends it (`rllib_altruism.connectors.lcf_observation`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

from freeform_reconfig import infos
from rllib_altruism.action_distribution import MODEL_LOG_STD_SCHEDULE, log_std_at
from rllib_altruism.mixing import MIX_ALTRUISM, MIX_COORDINATED

# ---- episode metric keys: the env's `episode_metrics` keys, logged as they are (their one
# place is freeform_reconfig.infos) ----
CONGRUENCE = infos.CONGRUENCE
TOPOLOGICAL_CONGRUENCE = infos.TOPOLOGICAL_CONGRUENCE
CONFLICT_RATE = infos.CONFLICT_RATE
COLLISION_RATE, LOOP_RATE, BREAK_RATE = (infos.kind_rate(kind) for kind in infos.CONFLICT_KINDS)
RECONFIGURATION_TIME = infos.RECONFIGURATION_TIME
SUCCESS = infos.SUCCESS
EPISODE_METRIC_KEYS = infos.LOGGED_EPISODE_METRICS
INFO_EPISODE_METRICS = infos.EPISODE_METRICS
# Eq. (4) per episode: the mean over robots of the episode return.
GLOBAL_RETURN = "global_return"
# World steps sampled so far (top-level result key): one step of all N robots of one world.
NUM_WORLD_STEPS_SAMPLED_LIFETIME = "num_world_steps_sampled_lifetime"
# the scheduled log-std the next iteration samples with (model_config["log_std_schedule"])
POLICY_LOG_STD = "policy_log_std"

# ---- alpha metric keys ----
ALPHA_METRICS_KEY = "altruism_alpha"
ALPHA_MEAN = "mean"
ALPHA_STD = "std"
ALPHA_MIN = "min"
ALPHA_MAX = "max"
ALPHA_PER_ROBOT_PREFIX = "robot_"  # + robot id: "robot_7"

# ---- CoPO's LCF distribution (units of pi/2) ----
LCF_METRICS_KEY = "copo_lcf"
LCF_MEAN = "mean"
LCF_STD = "std"
# Mean over the iteration's finished episodes of the LCFs their robots drew and observed.
LCF_DRAWN_MEAN = "drawn_mean"


def alpha_statistics(alpha: np.ndarray) -> dict[str, float]:
    """The logged summary of one alpha vector."""
    stats = {
        ALPHA_MEAN: float(np.mean(alpha)),
        ALPHA_STD: float(np.std(alpha)),
        ALPHA_MIN: float(np.min(alpha)),
        ALPHA_MAX: float(np.max(alpha)),
    }
    stats.update({f"{ALPHA_PER_ROBOT_PREFIX}{i}": float(a) for i, a in enumerate(alpha)})
    return stats


class NeighbourPPOMetricsCallback(RLlibCallback):
    """Logs the env's episode metrics and the mix's parameters (alpha, or CoPO's LCF)."""

    @override(RLlibCallback)
    def on_episode_end(
        self, *, episode, env_runner=None, metrics_logger=None, prev_episode_chunks=(), **kwargs
    ) -> None:
        if metrics_logger is None:
            return
        metrics_logger.log_value(
            GLOBAL_RETURN, global_return(episode, prev_episode_chunks), reduce="mean"
        )
        mix = getattr(getattr(env_runner, "config", None), "advantage_mix", None)
        if mix == MIX_COORDINATED:
            metrics_logger.log_value(
                (LCF_METRICS_KEY, LCF_DRAWN_MEAN), episode_lcf(episode), reduce="mean"
            )
        metrics = _last_episode_metrics(episode)
        if metrics is None:
            return
        for key in EPISODE_METRIC_KEYS:
            if key in metrics:
                metrics_logger.log_value(key, float(metrics[key]), reduce="mean")

    @override(RLlibCallback)
    def on_sample_end(self, *, env_runner=None, metrics_logger=None, **kwargs) -> None:
        if metrics_logger is None or env_runner is None:
            return
        mix = getattr(env_runner.config, "advantage_mix", None)
        rl_module = env_runner.module
        rl_modules = rl_module.values() if isinstance(rl_module, MultiRLModule) else [rl_module]
        for sub_module in rl_modules:
            sub_module = sub_module.unwrapped()
            if not hasattr(sub_module, "get_alpha"):
                continue
            # Only the mix that reads a parameter logs it: alpha means nothing to IPPO.
            if mix == MIX_ALTRUISM:
                for key, value in alpha_statistics(sub_module.get_alpha()).items():
                    metrics_logger.log_value((ALPHA_METRICS_KEY, key), value, window=1)
            elif mix == MIX_COORDINATED:
                mean, std = (float(x) for x in sub_module.lcf_mean_std())
                metrics_logger.log_value((LCF_METRICS_KEY, LCF_MEAN), mean, window=1)
                metrics_logger.log_value((LCF_METRICS_KEY, LCF_STD), std, window=1)
            return  # one shared policy: its parameters are the population's

    @override(RLlibCallback)
    def on_train_result(self, *, algorithm=None, result=None, **kwargs) -> None:
        if algorithm is None or result is None:
            return
        slot_steps = result.get(NUM_ENV_STEPS_SAMPLED_LIFETIME)
        if slot_steps is not None:
            per_world_step = getattr(algorithm.config, "slots_per_env_step", 1)
            result[NUM_WORLD_STEPS_SAMPLED_LIFETIME] = float(slot_steps) / per_world_step
        schedule = (getattr(algorithm.config, "model_config", None) or {}).get(
            MODEL_LOG_STD_SCHEDULE
        )
        if schedule is not None and NUM_WORLD_STEPS_SAMPLED_LIFETIME in result:
            # NeighbourPPO.set_policy_log_std: on the Learners and every EnvRunner
            log_std = log_std_at(schedule, result[NUM_WORLD_STEPS_SAMPLED_LIFETIME])
            algorithm.set_policy_log_std(log_std)
            result[POLICY_LOG_STD] = log_std


def global_return(episode: Any, prev_episode_chunks: Any = ()) -> float:
    """Eq. (4) of one finished episode: its return summed over all its chunks, per robot.

    A MultiAgentEpisode's return is the sum over its robots (agents), so it is divided by
    their number; a SingleAgentEpisode (the vector path's slot) is one robot's.
    """
    chunks = [*(prev_episode_chunks or ()), episode]
    total = sum(float(chunk.get_return()) for chunk in chunks)
    agent_ids = getattr(episode, "agent_ids", None)
    return total / max(len(agent_ids), 1) if agent_ids is not None else total


def episode_lcf(episode: Any) -> float:
    """The mean LCF the episode's robots drew (the last entry of their observations, where
    `rllib_altruism.connectors.lcf_observation` appends it; constant along an episode)."""
    agent_episodes = getattr(episode, "agent_episodes", None)
    robots = [episode] if agent_episodes is None else list(agent_episodes.values())
    return float(np.mean([np.asarray(sa.get_observations(-1))[-1] for sa in robots]))


def _last_episode_metrics(episode: Any) -> dict | None:
    """The env's episode_metrics from any agent's last info (all agents carry the same)."""
    agent_episodes = getattr(episode, "agent_episodes", None)
    if agent_episodes is None:
        infos = [episode.get_infos(-1)]
    else:
        infos = [sa.get_infos(-1) for sa in agent_episodes.values()]
    for info in infos:
        if isinstance(info, dict) and INFO_EPISODE_METRICS in info:
            return info[INFO_EPISODE_METRICS]
    return None
