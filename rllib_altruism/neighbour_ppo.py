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

Sampling paths (``env_runners(vector_sampling=...)``):

* ``vector_sampling=True`` (the default): RLlib's `SingleAgentEnvRunner`
  (our `rllib_altruism.env.SlotEnvRunner`, ``gym_env_vectorize_mode="vector_entry_point"``)
  over `freeform_reconfig.vector_env`, one slot per robot, one RLModule
  (``DEFAULT_MODULE_ID``). The robot id comes from the slot's ``module_index`` info.
* ``vector_sampling=False``: RLlib's `MultiAgentEnvRunner` over the ``MultiAgentEnv``, one
  agent per robot, all mapped to `SHARED_POLICY_ID`. The robot id comes from the agent id.

Both paths count alike: ``num_envs_per_env_runner`` is worlds per EnvRunner, and an *env
step* is one world step (N robot rows). ``train_batch_size(_per_learner)`` and
``rollout_fragment_length`` are in world steps on both paths, so one iteration trains on
``train_batch_size * N`` rows either way (``minibatch_size`` counts rows, as always). RLlib
itself counts a vector slot's step as an env step, so on the vector path
`total_train_batch_size` (what RLlib's sampling loop reads) is ``N`` times the world-step
batch, and RLlib's ``num_env_steps_sampled*`` metrics (and ``episode_return_mean``, a robot's
return rather than the sum over robots) are per slot; ``num_agent_steps_sampled*`` (agent =
robot) means the same on both paths. `module_id` names the RLModule of the config's path; a
checkpoint of one path restores into an algorithm of the other (`NeighbourPPO`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import ray
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core import (
    COMPONENT_LEARNER,
    COMPONENT_LEARNER_GROUP,
    COMPONENT_RL_MODULE,
    DEFAULT_MODULE_ID,
)
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from rllib_altruism.action_distribution import (
    GAUSSIAN,
    LOG_STD_BOUND,
    MODEL_ACTION_DISTRIBUTION,
    MODEL_INITIAL_LOG_STD,
    MODEL_LOG_STD_SCHEDULE,
    NeighbourPPOCatalog,
    check_action_distribution,
    check_log_std_schedule,
)
from rllib_altruism.callbacks import NeighbourPPOMetricsCallback
from rllib_altruism.connectors.neighbour_advantages import (
    DEFAULT_DONE_ROW_KEEP_SHARE,
    SIGNAL_GLOBAL,
    SIGNAL_MEAN_FIELD,
)
from rllib_altruism.env import SlotEnvRunner
from rllib_altruism.garbage_collection import fewer_collections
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

# The values of `neighbour_signal`: R^MF, the mean reward of the robot's neighbours; or the
# mean reward of all robots.
NEIGHBOUR_SIGNALS = (SIGNAL_MEAN_FIELD, SIGNAL_GLOBAL)

# Multi-agent path only (see `get_rollout_fragment_length`).
MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH = 200
# Worlds per EnvRunner when a config sets no ``num_envs_per_env_runner``. On the vector path
# an env step's fixed costs (the batched world's numpy calls, the RLModule's forward pass, the
# connector pipelines) are paid once for all its worlds: RLlib's default of 1 world trained the
# comparison's configuration at under a third of the speed of 20 (661 against 2246
# agent-steps/s side by side, benchmarks/results/train_throughput_comparison.json). With the
# family's usual 4000-world-step batch, 20 worlds fill an iteration with one 200-step
# sample() call. The multi-agent path keeps RLlib's 1, its fastest (its cost per call grows
# with the square of the episodes a call finishes).
DEFAULT_VECTOR_WORLDS_PER_ENV_RUNNER = 20
DEFAULT_MULTI_AGENT_WORLDS_PER_ENV_RUNNER = 1
# model_config switches that make RLlib's default RLModule stateful (recurrent).
STATEFUL_MODEL_KEYS = ("use_lstm", "use_attention")
# One Adam step per training iteration; Adam makes the step ~lr whatever the gradient's scale.
DEFAULT_META_LR = 0.01


# EnvRunner faults (`NeighbourPPOConfig.__init__`; README "Reliability"). A remote EnvRunner
# whose process dies is restarted by Ray as an identical copy (same worker index, weights
# synced from the learner) and the iteration goes on without it; with the limits below a
# runner that keeps dying (an env bug, not a lost machine) stops the run instead of spinning.
# Restarts of one EnvRunner over the run: RLlib's 1000 would hide a crash loop for hours.
DEFAULT_MAX_ENV_RUNNER_RESTARTS = 100
# Seconds an EnvRunner that raised waits before its process ends and Ray restarts it (time
# for its error to reach the driver's log). Ours has no remote service to spare from
# reconnection storms, RLlib's reason for its 60 s, so 5 s keeps a long run from idling.
DEFAULT_DELAY_BETWEEN_ENV_RUNNER_RESTARTS_S = 5.0
# Failed EnvRunner calls in a row before the algorithm gives up (RLlib's default is 100).
DEFAULT_CONSECUTIVE_ENV_RUNNER_FAILURES_TOLERANCE = 20


# RLlib's default when no vector entry point is asked for (the multi-agent path's value).
_DEFAULT_VECTORIZE_MODE = "sync"
VECTOR_ENTRY_POINT = "vector_entry_point"


def map_to_shared_policy(agent_id: Any, episode: Any = None, **kwargs) -> str:
    """Policy mapping: every robot acts with the shared policy."""
    return SHARED_POLICY_ID


def shared_module(env_runner: Any) -> Any:
    """The shared policy's RLModule (unwrapped) on an EnvRunner of either path, or None.

    A `SingleAgentEnvRunner` holds the RLModule itself, a `MultiAgentEnvRunner` a
    MultiRLModule with it under `SHARED_POLICY_ID`.
    """
    module = getattr(env_runner, "module", None)
    if module is None:
        return None
    if isinstance(module, MultiRLModule):
        module = (
            module[SHARED_POLICY_ID] if SHARED_POLICY_ID in module else module[DEFAULT_MODULE_ID]
        )
    return module.unwrapped()


def _on_shared_module(env_runner: Any, func: Any) -> None:
    module = shared_module(env_runner)
    if module is not None:  # a local EnvRunner beside remote ones may hold no RLModule
        func(module)


def _map_to_default_module(agent_id: Any, episode: Any = None, **kwargs) -> str:
    return DEFAULT_MODULE_ID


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
    # The sampling path a new config starts on (see the module docstring).
    default_vector_sampling: bool = True

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or NeighbourPPO)

        # Shared settings (documented in `training()`).
        self.neighbour_signal = SIGNAL_MEAN_FIELD
        self.mean_field_vf_loss_coeff = 1.0
        self.global_vf_loss_coeff = 1.0
        self.meta_step = False
        self.meta_lr = DEFAULT_META_LR
        self.learn_from_done_rows = False
        self.done_row_keep_share = DEFAULT_DONE_ROW_KEEP_SHARE

        self.vector_sampling = self.default_vector_sampling
        # None: the sampling path's default (see `num_envs_per_env_runner`).
        self.num_envs_per_env_runner = None
        # The env clips out-of-range actions itself (freeform_reconfig's action space is
        # Box(-1, 1), where RLlib's unsquash would be a clip): RLlib's per-slot unsquash
        # cost a quarter of a vector sample() call and changes nothing the env does.
        self.normalize_actions = False
        # The env's episode metrics and alpha / LCF in every result (replace to log other
        # things; chain `NeighbourPPOMetricsCallback` in a list to keep them).
        self.callbacks(NeighbourPPOMetricsCallback)
        # A dead remote EnvRunner is restarted and training goes on (see the constants).
        self.fault_tolerance(
            restart_failed_env_runners=True,
            max_num_env_runner_restarts=DEFAULT_MAX_ENV_RUNNER_RESTARTS,
            delay_between_env_runner_restarts_s=DEFAULT_DELAY_BETWEEN_ENV_RUNNER_RESTARTS_S,
            num_consecutive_env_runner_failures_tolerance=(
                DEFAULT_CONSECUTIVE_ENV_RUNNER_FAILURES_TOLERANCE
            ),
        )

    @override(PPOConfig)
    def env_runners(
        self, *, vector_sampling: bool | None = NotProvided, **kwargs
    ) -> NeighbourPPOConfig:
        """Sets the EnvRunner settings; RLlib's arguments pass through unchanged.

        Args:
            vector_sampling: True: sample through `freeform_reconfig.vector_env` with RLlib's
                `SingleAgentEnvRunner` (one slot per robot; the default);
                False: through the ``MultiAgentEnv`` with RLlib's `MultiAgentEnvRunner`. On
                both, ``num_envs_per_env_runner`` counts worlds (see the module docstring).

        Returns:
            This config.
        """
        super().env_runners(**kwargs)
        self._set_provided(vector_sampling=vector_sampling)
        return self

    @property
    def vector_sampling(self) -> bool:
        """Whether the config samples through the vector env (see `env_runners`)."""
        return self._vector_sampling

    @vector_sampling.setter
    def vector_sampling(self, value: bool) -> None:
        # A property so that every way of setting it (builder, config dict, YAML) also
        # switches what goes with the path: the policy set (single- or multi-agent), the
        # runner and the vectorize mode.
        self._vector_sampling = value
        if value is True:
            self.multi_agent(policies={DEFAULT_MODULE_ID}, policy_mapping_fn=_map_to_default_module)
            self.env_runner_cls = SlotEnvRunner
            self.gym_env_vectorize_mode = VECTOR_ENTRY_POINT
        elif value is False:
            self.multi_agent(policies={SHARED_POLICY_ID}, policy_mapping_fn=map_to_shared_policy)
            if self.env_runner_cls is SlotEnvRunner:
                self.env_runner_cls = None  # RLlib picks its MultiAgentEnvRunner
            if self.gym_env_vectorize_mode == VECTOR_ENTRY_POINT:
                self.gym_env_vectorize_mode = _DEFAULT_VECTORIZE_MODE

    @property
    def num_envs_per_env_runner(self) -> int:
        """Worlds per EnvRunner: as set, else the sampling path's default (20 worlds on the
        vector path, 1 on the multi-agent path; see the constants)."""
        worlds = self._num_envs_per_env_runner
        if worlds is not None:
            return worlds
        if self.vector_sampling:
            return DEFAULT_VECTOR_WORLDS_PER_ENV_RUNNER
        return DEFAULT_MULTI_AGENT_WORLDS_PER_ENV_RUNNER

    @num_envs_per_env_runner.setter
    def num_envs_per_env_runner(self, value: int | None) -> None:
        # A property so that a config that sets nothing gets its path's default whichever
        # path it ends on, and every way of setting it (builder, config dict, YAML) counts.
        self._num_envs_per_env_runner = value

    @override(PPOConfig)
    def to_dict(self) -> dict[str, Any]:
        # RLlib's dict is ``vars(self)``: the setting under its public name (None: the path's
        # default), so that `update_from_dict` and comparisons with the defaults see it.
        config = super().to_dict()
        config["num_envs_per_env_runner"] = config.pop("_num_envs_per_env_runner")
        return config

    @property
    def module_id(self) -> str:
        """The id of the shared policy's RLModule on this config's sampling path."""
        return DEFAULT_MODULE_ID if self.vector_sampling else SHARED_POLICY_ID

    @property
    def slots_per_env_step(self) -> int:
        """RLlib env steps per world step: N on the vector path (a slot each), else 1."""
        return self.num_robots if self.vector_sampling else 1

    @property
    @override(PPOConfig)
    def total_train_batch_size(self) -> int:
        """The train batch in RLlib's env steps (slot steps on the vector path).

        ``train_batch_size_per_learner`` counts world steps on both paths; RLlib's sampling
        loop reads this property and counts a vector slot's step as an env step.
        """
        return super().total_train_batch_size * self.slots_per_env_step

    @override(PPOConfig)
    def get_rollout_fragment_length(self, worker_index: int = 0) -> int:
        """World steps per world and `sample()` call: RLlib's "auto" (capped on one path).

        "auto" is RLlib's: the train batch shared out over all worlds of all EnvRunners (in
        world steps on both paths), so each EnvRunner fills its share of an iteration in one
        `sample()` call. On the multi-agent path it is capped at
        `MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH`: RLlib 2.60's MultiAgentEnvRunner numpy-izes every
        episode finished so far in a `sample()` call on every env step, so a call's cost grows
        with the square of its finished episodes (once a policy solves a pair in ~15 steps, one
        4000-step call holds ~250 episodes). Capped fragments keep that term negligible; RLlib
        still samples until the train batch is full. The SingleAgentEnvRunner of the vector
        path numpy-izes an episode once, when it ends, so its calls need no cap. An explicit
        ``rollout_fragment_length`` is used as given.
        """
        if self.rollout_fragment_length != "auto":
            return self.rollout_fragment_length
        if self.vector_sampling:
            worlds = self.num_envs_per_env_runner * (self.num_env_runners or 1)
            return max(1, -(-self.world_steps_per_iteration // worlds))
        length = super().get_rollout_fragment_length(worker_index)
        return min(length, MAX_AUTO_ROLLOUT_FRAGMENT_LENGTH)

    @property
    def world_steps_per_iteration(self) -> int:
        """The train batch in world steps (``train_batch_size_per_learner * num_learners``)."""
        return super().total_train_batch_size

    @override(PPOConfig)
    def validate_train_batch_size_vs_rollout_fragment_length(self) -> None:
        if not self.vector_sampling:
            super().validate_train_batch_size_vs_rollout_fragment_length()
            return
        # RLlib's check, in world steps: an explicit fragment must fill the batch within 10%.
        if self.rollout_fragment_length == "auto" or self.in_evaluation:
            return
        worlds = self.num_envs_per_env_runner * max(self.num_env_runners, 1)
        per_round = worlds * self.rollout_fragment_length
        target = self.world_steps_per_iteration
        batch = -(-target // per_round) * per_round
        if batch - target > 0.1 * target:
            raise ValueError(
                f"train_batch_size {target} world steps cannot be sampled within 10% by "
                f"{worlds} worlds x rollout_fragment_length {self.rollout_fragment_length}; "
                f"set rollout_fragment_length to 'auto' or {max(1, target // worlds)}"
            )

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
        # PPO's check compares `minibatch_size` (rows) with `train_batch_size_per_learner`,
        # which counts world steps in this family: a batch holds N rows per world step.
        # Check it in rows here, and let PPO's check see a minibatch that fits.
        minibatch, batch = self.minibatch_size, self.train_batch_size_per_learner
        rows = batch * self.num_robots if isinstance(batch, int) else None
        if isinstance(minibatch, int) and rows is not None and minibatch > rows:
            raise ValueError(
                f"minibatch_size ({minibatch} rows) must be <= the train batch in rows: "
                f"train_batch_size_per_learner ({batch} world steps) x {self.num_robots} robots "
                f"= {rows}"
            )
        # object.__setattr__: a frozen config (validated again by RLlib) refuses setattr.
        try:
            if isinstance(minibatch, int) and rows is not None:
                object.__setattr__(self, "minibatch_size", min(minibatch, batch))
            super().validate()
        finally:
            object.__setattr__(self, "minibatch_size", minibatch)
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
        if not isinstance(self.vector_sampling, bool):
            raise ValueError(f"vector_sampling must be True or False, got {self.vector_sampling!r}")
        if self.vector_sampling and self.critic_sees_neighbours and self.num_learners > 1:
            # Learners get shards of the batch's episodes; on the vector path a world's slots
            # are separate episodes and a shard would miss some robots' neighbours.
            raise ValueError(
                f"{type(self).__name__}'s critic reads the other slots of each robot's world, "
                f"which num_learners={self.num_learners} would shard apart on the vector path: "
                "use one Learner or env_runners(vector_sampling=False)"
            )
        check_action_distribution(self.model_config.get(MODEL_ACTION_DISTRIBUTION, GAUSSIAN))
        initial_log_std = self.model_config.get(MODEL_INITIAL_LOG_STD)
        if initial_log_std is not None and (
            isinstance(initial_log_std, bool)
            or not isinstance(initial_log_std, (int, float))
            or not -LOG_STD_BOUND < initial_log_std < LOG_STD_BOUND
        ):
            raise ValueError(
                f"model_config['{MODEL_INITIAL_LOG_STD}'] must be a number in "
                f"(-{LOG_STD_BOUND:g}, {LOG_STD_BOUND:g}) or None, got {initial_log_std!r}"
            )
        schedule = self.model_config.get(MODEL_LOG_STD_SCHEDULE)
        if schedule is not None:
            check_log_std_schedule(schedule)
            if not self.model_config.get("free_log_std"):
                raise ValueError(
                    f"model_config['{MODEL_LOG_STD_SCHEDULE}'] needs model_config['free_log_std']"
                    " = True (one log-std parameter to schedule), got "
                    f"{self.model_config.get('free_log_std')!r}"
                )
            if self.model_config.get(MODEL_ACTION_DISTRIBUTION, GAUSSIAN) != GAUSSIAN:
                raise ValueError(
                    f"model_config['{MODEL_LOG_STD_SCHEDULE}'] works with the gaussian action "
                    "distribution only"
                )
        if self.critic_sees_neighbours and self.model_config.get("vf_share_layers"):
            raise ValueError("a neighbour-aware critic needs vf_share_layers=False, got True")

    @override(PPOConfig)
    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        from rllib_altruism.connectors.observation_batch import fast_env_to_module_piece

        # RLlib's pieces read every slot's latest observation through the episode's general
        # indexing and stack them item by item; ours stack them at once (the same batch,
        # tested against them). Subclasses insert their pieces before LatestObservationsToBatch.
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        return _with_fast_twins(pipeline, fast_env_to_module_piece)

    @override(PPOConfig)
    def build_module_to_env_connector(self, env=None, spaces=None):
        from rllib_altruism.connectors.unbatch import fast_module_to_env_piece

        # RLlib's pieces split every slot's row into items through dm-tree and stack them
        # back for the vector env; ours leave the arrays whole where the rows are the
        # episodes in order (the same output, tested against them).
        pipeline = super().build_module_to_env_connector(env=env, spaces=spaces)
        return _with_fast_twins(pipeline, fast_module_to_env_piece)

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from rllib_altruism.rl_module import NeighbourPPOTorchRLModule

        # the catalog picks the action distribution (`rllib_altruism.action_distribution`)
        return RLModuleSpec(
            module_class=NeighbourPPOTorchRLModule, catalog_class=NeighbourPPOCatalog
        )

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
                # RLlib's Gaussian as it starts, unless model_config asks otherwise
                MODEL_ACTION_DISTRIBUTION: GAUSSIAN,
                MODEL_INITIAL_LOG_STD: None,
                MODEL_LOG_STD_SCHEDULE: None,
            }
            | self._mix_model_config()
        )

    def _mix_model_config(self) -> dict[str, Any]:
        """The ``model_config`` entries that start the mix's parameter (none here)."""
        return {}


class NeighbourPPO(PPO):
    """PPO's training step; the differences live in the learner, connectors and RLModule.

    `restore_from_path` also takes a checkpoint of the other sampling path (its RLModule has
    the other id, see `NeighbourPPOConfig.module_id`): then it restores the shared policy's
    RLModule (weights, alpha, LCF) into this algorithm's and syncs it to the EnvRunners; the
    optimiser and sampling state stay this algorithm's.
    """

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> AlgorithmConfig:
        return NeighbourPPOConfig()

    @override(PPO)
    def training_step(self) -> None:
        # Receiving the sampled episodes and batching them allocates hundreds of thousands
        # of small objects; the collector's default passes over them cost more than the
        # batching (`rllib_altruism.garbage_collection`).
        with fewer_collections():
            return super().training_step()

    def foreach_policy_module(self, func) -> None:
        """``func(module)`` on the shared policy's RLModule (unwrapped) on every Learner and
        every EnvRunner (both groups), for state that PPO's update does not move (alpha, a
        scheduled log-std). Straight to the EnvRunners' RLModules: a weight sync would skip
        them, since they only take weights newer (by update count) than the ones they hold.
        """
        module_id = self.config.module_id
        self.learner_group.foreach_learner(
            lambda learner: func(learner.module[module_id].unwrapped())
        )
        for group in (self.env_runner_group, getattr(self, "eval_env_runner_group", None)):
            if group is not None:
                group.foreach_env_runner(
                    lambda runner: _on_shared_module(runner, func), local_env_runner=True
                )

    def set_policy_log_std(self, log_std: float) -> None:
        """Sets the policy's scheduled log-std (``model_config["log_std_schedule"]``)
        everywhere, so that the next ``sample()`` draws with it and the next update's ratios
        compare like with like."""
        import torch

        def fill(module) -> None:
            with torch.no_grad():
                module.pi.log_std.fill_(log_std)

        self.foreach_policy_module(fill)

    @override(PPO)
    def restore_from_path(self, path, *args, component=None, **kwargs) -> None:
        ours = self.config.module_id
        modules = Path(path) / COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER / COMPONENT_RL_MODULE
        theirs = {p.name for p in modules.iterdir() if p.is_dir()} if modules.is_dir() else set()
        other = {SHARED_POLICY_ID, DEFAULT_MODULE_ID} - {ours}
        if component is not None or ours in theirs or theirs != other:
            super().restore_from_path(path, *args, component=component, **kwargs)
        else:
            (their_id,) = theirs
            target = f"{COMPONENT_LEARNER_GROUP}/{COMPONENT_LEARNER}/{COMPONENT_RL_MODULE}/{ours}"
            super().restore_from_path(modules / their_id, *args, component=target, **kwargs)
        self._push_learner_weights_to_env_runners()

    def _push_learner_weights_to_env_runners(self) -> None:
        """Every remote EnvRunner takes the learner's weights now, and this call waits for it.

        RLlib's restore syncs them with an asynchronous ``set_state`` call that it drops while
        another is still running on that EnvRunner (one request in flight at a time by
        default): the build's own sync, while a remote EnvRunner of many worlds is still
        constructing, as in `Algorithm.from_checkpoint`, which restores right after it
        builds (and any restore that comes as soon). The first ``sample()`` after the restore
        then drew with the weights the EnvRunner was built with
        (``tests/rllib_altruism/test_algorithms.py`` shows it). Ray runs one caller's calls to
        an actor in order, so this blocking call lands after any still running.
        """
        state = self.learner_group.get_state(
            components=[f"{COMPONENT_LEARNER}/{COMPONENT_RL_MODULE}"], inference_only=True
        )[COMPONENT_LEARNER]
        weights = ray.put({COMPONENT_RL_MODULE: state[COMPONENT_RL_MODULE]})
        for group in (self.env_runner_group, getattr(self, "eval_env_runner_group", None)):
            if group is not None and group.num_remote_env_runners():
                group.foreach_env_runner(
                    lambda runner: runner.set_state(ray.get(weights)), local_env_runner=False
                )


def _with_fast_twins(pipeline, fast_twin):
    """The pipeline with each piece that has a fast twin (``fast_twin(piece)``) replaced."""
    for piece in list(pipeline.connectors):
        twin = fast_twin(piece)
        if twin is not None:
            pipeline.insert_before(type(piece), twin)
            pipeline.remove(type(piece))
    return pipeline
