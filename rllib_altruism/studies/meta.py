"""The outer loop: Tune's population-based training of AltruismPPO over the altruism factors.

A population of AltruismPPO trials trains side by side under Tune's `PopulationBasedTraining`
(PBT). Every ``perturbation_interval`` training iterations the scheduler ranks the trials on
eq. (4), the mean over robots of the episode return (`GLOBAL_RETURN_METRIC`, logged by
`rllib_altruism.callbacks` every iteration); a trial in the bottom ``quantile_fraction``
*exploits* one of the top quantile (continues from its checkpoint: weights, alpha, optimiser
state, the meta step's Adam moments) and *explores* (perturbs that trial's alphas, robot by
robot). With ``meta_step=True`` each trial also runs the in-Learner gradient meta step after
every PPO update; the two then work on the same alpha vector.

How alpha, which lives in the RLModule state and not in the config, is perturbed
----------------------------------------------------------------------------------

PBT explores by editing a trial's *config* (``hyperparam_mutations``); the alpha vector is
not a config key (`initial_alpha` only starts a run) but the RLModule's buffer, which the
exploited checkpoint restores. So the perturbation travels as an instruction:

1. `AlphaPerturbation` is PBT's ``custom_explore_fn``. On exploit it writes, into the new
   config, `ALPHA_PERTURBATION_KEY`: ``{"id": ..., "ops": [[op, value], ...]}``, one op per
   robot drawn in the driver: ``["scale", f]`` (f one of ``perturbation_factors``) or, with
   ``resample_probability``, ``["resample", a]`` (a uniform in ``alpha_bounds``). The
   instruction is part of the trial's config, so Tune's logs and ``params.json`` show it.
2. Tune stops the trial, starts it again with the new config and restores the exploited
   trial's checkpoint (`Algorithm.load_checkpoint`): weights and that trial's alphas.
3. `PopulationAltruismPPO.load_checkpoint` then applies the instruction to the restored
   alphas, ``clip(op_i(alpha_i), *alpha_bounds)``, sets them on the Learner and every
   EnvRunner (`AltruismPPO.set_alpha`), and records the instruction's id in the algorithm
   state. Its next checkpoint therefore carries the perturbed alphas and the id; restoring
   that checkpoint (a retried trial, ``Tuner.restore``) does not perturb a second time.

So alpha stays in the module state and in every checkpoint; nothing rebuilds the algorithm
with a new ``initial_alpha``. A ``scale`` op keeps the sign (and 0 stays 0): with
``resample_probability=0`` a population that starts at alpha = 0 never leaves it.

The population
--------------

``population_size`` members per point of the config's grid: each member gets its own seed
(``seed + k``; ``seed`` is the config's, else the meta block's), and its initial alphas are
either the config's ``initial_alpha`` (``initial_alphas="config"``) or drawn uniformly in
``alpha_bounds`` per robot and member (``"uniform"``, from the member's seed). Synchronous
PBT (``synch=True``, the default) ranks all members at the same iteration, so on a machine
where members take turns no member is judged on a shorter run than another. An exploit copies
the exploited member's whole config, as Tune's PBT does, its seed included: right after it the
two members share weights and seed and differ in their alphas only.

Faces
-----

* Python: `run_population(config, MetaSettings(...), name=..., stop=...)`.
* ``rllib-altruism meta file EXPERIMENT.yaml``: ``train file``'s format whose AltruismPPO
  entries may hold a ``meta:`` block (`MetaSettings`; the file format is
  `rllib_altruism.studies.meta_file`, the command `rllib_altruism.studies.commands`), with
  ``train file``'s options but ``--num-samples``: ``--population-size`` replaces the block's.
* The tuned example ``tuned_examples/altruism_ppo/line_to_L_meta.yaml`` and its Python twin,
  which ends in `rllib_altruism.studies.commands.run_meta_script`.
"""

from __future__ import annotations

import copy
import uuid
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from ray.rllib.utils.annotations import override

from rllib_altruism.altruism_ppo import (
    DEFAULT_ALPHA_BOUNDS,
    AltruismPPO,
    AltruismPPOConfig,
)
from rllib_altruism.callbacks import ALPHA_METRICS_KEY, ALPHA_STD, GLOBAL_RETURN
from rllib_altruism.mixing import ALPHA_PERSONAL
from rllib_altruism.rl_module import DEFAULT_NUM_ROBOTS
from rllib_altruism.studies.launch import fit, restored_tuner, run_config
from rllib_altruism.studies.progress import progress_reporter

# ---- metric keys (Tune's flattened result keys) ----
ENV_RUNNER_RESULTS = "env_runners"
GLOBAL_RETURN_METRIC = f"{ENV_RUNNER_RESULTS}/{GLOBAL_RETURN}"
ALPHA_STD_METRIC = f"{ENV_RUNNER_RESULTS}/{ALPHA_METRICS_KEY}/{ALPHA_STD}"
# The algorithm whose per-robot alphas the population perturbs.
META_ALGORITHM = "AltruismPPO"
# ---- the perturbation instruction (a config key of PopulationAltruismPPOConfig) ----
ALPHA_PERTURBATION_KEY = "alpha_perturbation"
OP_SCALE = "scale"
OP_RESAMPLE = "resample"
# The algorithm-state key of the last instruction applied (so a restore applies it once).
APPLIED_PERTURBATION_STATE = "applied_alpha_perturbation"

# Tune's own PBT defaults, kept so the meta block reads like Tune's arguments.
DEFAULT_PERTURBATION_FACTORS = (1.2, 0.8)
DEFAULT_RESAMPLE_PROBABILITY = 0.25
DEFAULT_QUANTILE_FRACTION = 0.25


# ---------------------------------------------------------------------------------------------
# The meta: block
# ---------------------------------------------------------------------------------------------


class MetaSettings(BaseModel):
    """The ``meta:`` block of an experiment entry: the population and how it is perturbed.

    Args:
        population_size: Trials in the population (per point of the config's grid), >= 2.
        perturbation_interval: Training iterations between two rankings of the population.
        burn_in_period: Training iterations before the first ranking.
        quantile_fraction: Share of the population (in (0, 0.5]) that exploits, and that is
            exploited: the bottom and the top quantile.
        resample_probability: Per robot and exploit, the probability in [0, 1] that its alpha
            is drawn anew (uniform in ``alpha_bounds``) instead of scaled.
        perturbation_factors: The factors (> 0) a scaled alpha is multiplied by, one drawn
            per robot; the result is clipped into ``alpha_bounds``.
        metric: The result key the population is ranked on (eq. (4) by default).
        mode: ``max`` or ``min``: whether a higher ``metric`` is better.
        meta_step: Whether each trial also runs the in-Learner gradient meta step (replaces
            the config's ``meta_step``).
        initial_alphas: ``config``: every member starts from the config's ``initial_alpha``;
            ``uniform``: each member's alphas are drawn uniformly in ``alpha_bounds``.
        synch: Synchronous PBT (every member is ranked at the same iteration); False is
            Tune's asynchronous PBT.
        seed: Seeds the perturbations and the uniform initial alphas, and the members'
            ``seed`` when the config sets none.
    """

    model_config = ConfigDict(extra="forbid", strict=True, title="the meta block")

    population_size: int = Field(4, ge=2)
    perturbation_interval: int = Field(4, ge=1)
    burn_in_period: int = Field(0, ge=0)
    quantile_fraction: float = Field(DEFAULT_QUANTILE_FRACTION, gt=0, le=0.5)
    resample_probability: float = Field(DEFAULT_RESAMPLE_PROBABILITY, ge=0, le=1)
    perturbation_factors: list[Annotated[float, Field(gt=0)]] = Field(
        list(DEFAULT_PERTURBATION_FACTORS), min_length=1
    )
    metric: str = GLOBAL_RETURN_METRIC
    mode: Literal["max", "min"] = "max"
    meta_step: bool = False
    initial_alphas: Literal["config", "uniform"] = "config"
    synch: bool = True
    seed: int = 0


# ---------------------------------------------------------------------------------------------
# Explore: the perturbation instruction, and applying it
# ---------------------------------------------------------------------------------------------


def _num_robots(config: Mapping[str, Any]) -> int:
    # As `NeighbourPPOConfig.num_robots` reads it.
    return int((config.get("env_config") or {}).get("num_modules", DEFAULT_NUM_ROBOTS))


def _alpha_bounds(config: Mapping[str, Any]) -> tuple[float, float]:
    low, high = config.get("alpha_bounds") or DEFAULT_ALPHA_BOUNDS
    return float(low), float(high)


class AlphaPerturbation:
    """PBT's ``custom_explore_fn``: adds a per-robot alpha perturbation to the new config.

    Args:
        resample_probability: Per robot, the probability of ``resample`` instead of ``scale``.
        perturbation_factors: The ``scale`` factors, one drawn per robot.
        seed: Seeds the draws (in the driver, where PBT explores).
    """

    def __init__(
        self,
        resample_probability: float = DEFAULT_RESAMPLE_PROBABILITY,
        perturbation_factors: Sequence[float] = DEFAULT_PERTURBATION_FACTORS,
        seed: int | None = None,
    ):
        self.resample_probability = float(resample_probability)
        self.perturbation_factors = [float(f) for f in perturbation_factors]
        self._rng = np.random.default_rng(seed)

    def __call__(self, config: dict) -> dict:
        low, high = _alpha_bounds(config)
        ops = []
        for _ in range(_num_robots(config)):
            if self._rng.random() < self.resample_probability:
                ops.append([OP_RESAMPLE, float(self._rng.uniform(low, high))])
            else:
                ops.append([OP_SCALE, float(self._rng.choice(self.perturbation_factors))])
        config[ALPHA_PERTURBATION_KEY] = {"id": uuid.uuid4().hex, "ops": ops}
        return config


def perturbed_alpha(
    alpha: Sequence[float], ops: Sequence[Sequence[Any]], bounds: tuple[float, float]
) -> np.ndarray:
    """``clip(op_i(alpha_i), *bounds)`` for every robot i (see the module docstring)."""
    alpha = np.asarray(alpha, dtype=np.float64)
    if len(ops) != len(alpha):
        raise ValueError(f"{len(ops)} perturbation ops for {len(alpha)} robots")
    new = np.empty_like(alpha)
    for index, (op, value) in enumerate(ops):
        if op == OP_SCALE:
            new[index] = alpha[index] * float(value)
        elif op == OP_RESAMPLE:
            new[index] = float(value)
        else:
            raise ValueError(f"unknown alpha perturbation op {op!r} (robot {index})")
    return np.clip(new, *bounds).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# The trainable: AltruismPPO that applies a perturbation after an exploit's restore
# ---------------------------------------------------------------------------------------------


class PopulationAltruismPPOConfig(AltruismPPOConfig):
    """AltruismPPO's config plus the pending alpha perturbation (set by PBT, not by users)."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or PopulationAltruismPPO)
        # {"id": str, "ops": [[op, value], ...]} or None; see the module docstring.
        self.alpha_perturbation = None


class PopulationAltruismPPO(AltruismPPO):
    """AltruismPPO as a member of the population: applies the config's pending alpha
    perturbation once, right after Tune restores the exploited trial's checkpoint."""

    # The id of the last perturbation applied to this run's alphas (algorithm state).
    _applied_alpha_perturbation: str | None = None

    @classmethod
    @override(AltruismPPO)
    def get_default_config(cls) -> PopulationAltruismPPOConfig:
        return PopulationAltruismPPOConfig()

    # The ranking metric of the last iteration that finished an episode. PBT requires the
    # metric in every result, but an iteration shorter than an episode finishes none.
    _last_global_return: float = float("-inf")

    @override(AltruismPPO)
    def step(self) -> dict:
        """One training iteration; a result without finished episodes carries the member's
        last global return forward (-inf before its first episode: it ranks last)."""
        result = super().step()
        runners = result.setdefault(ENV_RUNNER_RESULTS, {})
        if GLOBAL_RETURN in runners:
            self._last_global_return = float(runners[GLOBAL_RETURN])
        else:
            runners[GLOBAL_RETURN] = self._last_global_return
        return result

    @override(AltruismPPO)
    def load_checkpoint(self, checkpoint_dir: str) -> None:
        super().load_checkpoint(checkpoint_dir)
        instruction = getattr(self.config, ALPHA_PERTURBATION_KEY, None)
        if instruction and instruction["id"] != self._applied_alpha_perturbation:
            bounds = tuple(self.config.alpha_bounds)
            self.set_alpha(perturbed_alpha(self.get_alpha(), instruction["ops"], bounds))
            self._applied_alpha_perturbation = instruction["id"]

    @override(AltruismPPO)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> dict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        if checkpoint_wants(self, APPLIED_PERTURBATION_STATE, components, not_components):
            state[APPLIED_PERTURBATION_STATE] = self._applied_alpha_perturbation
        return state

    @override(AltruismPPO)
    def set_state(self, state: dict) -> None:
        super().set_state(state)
        if APPLIED_PERTURBATION_STATE in state:
            self._applied_alpha_perturbation = state[APPLIED_PERTURBATION_STATE]


# ---------------------------------------------------------------------------------------------
# Building and running the population
# ---------------------------------------------------------------------------------------------


def population_param_space(config: Mapping[str, Any], settings: MetaSettings) -> dict:
    """The Tune param space of the population: `config` (an AltruismPPO config dict) with one
    seed per member (a grid), each member's initial alphas, and the meta block's meta step."""
    from ray import tune

    if config.get("alpha_sharing", ALPHA_PERSONAL) != ALPHA_PERSONAL:
        # PBT explores robot by robot (`AlphaPerturbation`), which would split a shared alpha.
        raise ValueError(
            f"alpha_sharing {config['alpha_sharing']!r}: the population loop perturbs each "
            "robot's alpha on its own and runs with alpha_sharing='personal' only"
        )
    space = copy.deepcopy(dict(config))
    space["meta_step"] = settings.meta_step
    space[ALPHA_PERTURBATION_KEY] = None
    base_seed = space.get("seed")
    if isinstance(base_seed, bool) or not isinstance(base_seed, int):  # None, or a search
        base_seed = settings.seed
    seeds = [base_seed + member for member in range(settings.population_size)]
    space["seed"] = tune.grid_search(seeds)
    if settings.initial_alphas == "uniform":
        low, high = _alpha_bounds(space)
        count = _num_robots(space)
        # robot id -> alpha (`initial_alpha` takes a number or such a dict)
        table = {
            seed: dict(
                enumerate(
                    np.random.default_rng([settings.seed, seed]).uniform(low, high, count).tolist()
                )
            )
            for seed in seeds
        }
        space["initial_alpha"] = tune.sample_from(lambda spec: table[spec.config["seed"]])
    return space


def build_scheduler(settings: MetaSettings):
    """Tune's `PopulationBasedTraining` for the meta block (ranked on ``settings.metric``)."""
    from ray.tune.schedulers import PopulationBasedTraining

    return PopulationBasedTraining(
        time_attr="training_iteration",
        metric=settings.metric,
        mode=settings.mode,
        perturbation_interval=settings.perturbation_interval,
        burn_in_period=settings.burn_in_period,
        quantile_fraction=settings.quantile_fraction,
        custom_explore_fn=AlphaPerturbation(
            settings.resample_probability, settings.perturbation_factors, seed=settings.seed
        ),
        synch=settings.synch,
    )


def build_tuner(
    config: AltruismPPOConfig | Mapping[str, Any],
    settings: MetaSettings,
    *,
    name: str,
    stop: Mapping[str, float] | None = None,
    storage_path: str | None = None,
    checkpoint_config: Mapping[str, Any] | None = None,
    max_failures: int = 0,
    time_budget_s: float | None = None,
):
    """A ``ray.tune.Tuner`` of the population (call ``.fit()``; `run_population` does).

    Args:
        config: An `AltruismPPOConfig` or its config dict (a Tune param space).
        settings: The meta block.
        name: The experiment name (its results folder).
        stop: Tune stop criteria per trial.
        storage_path: Where Tune writes results and checkpoints (Tune's default if None).
        checkpoint_config: Fields of ``ray.tune.CheckpointConfig``.
        max_failures: Restarts of a failed trial from its last checkpoint.
        time_budget_s: Wall-clock budget of the whole population.
    """
    from ray import tune

    return tune.Tuner(
        PopulationAltruismPPO,
        param_space=population_param_space(_config_dict(config), settings),
        tune_config=tune.TuneConfig(
            scheduler=build_scheduler(settings),
            num_samples=1,
            reuse_actors=False,
            time_budget_s=time_budget_s,
        ),
        run_config=run_config(
            name=name,
            reporter=population_progress_reporter(settings.metric),
            storage_path=storage_path,
            stop=dict(stop or {}),
            checkpoint_config=dict(checkpoint_config or {}),
            max_failures=max_failures,
        ),
    )


def population_progress_reporter(metric: str = GLOBAL_RETURN_METRIC):
    """``train file``'s progress table (`rllib_altruism.studies.progress`) plus what a population
    is watched for: global return (the ranking metric), alpha std, and each member's seed."""
    columns = {GLOBAL_RETURN_METRIC: "global return", ALPHA_STD_METRIC: "alpha std"}
    columns.setdefault(metric, metric)
    return progress_reporter(
        META_ALGORITHM, extra_columns=columns, parameter_columns={"seed": "seed"}
    )


def run_population(config, settings: MetaSettings, *, resume_from: str | None = None, **kwargs):
    """Builds the population's Tuner (arguments of `build_tuner`) and fits it.

    With ``resume_from`` (the folder of an interrupted run), ``Tuner.restore`` continues it
    instead: each member from its last checkpoint, with the scheduler's saved state.

    Returns:
        Tune's ResultGrid.
    """
    if resume_from is not None:
        space = population_param_space(_config_dict(config), settings)
        return fit(restored_tuner(resume_from, PopulationAltruismPPO, space))
    return fit(build_tuner(config, settings, **kwargs))


def _config_dict(config: AltruismPPOConfig | Mapping[str, Any]) -> Mapping[str, Any]:
    return config.to_dict() if isinstance(config, AltruismPPOConfig) else config


def checkpoint_wants(checkpointable, name: str, components, not_components) -> bool:
    """Whether a ``get_state(components, not_components=...)`` call asks for the state part
    ``name``: RLlib 2.60 answers it with the private ``Checkpointable._check_component``, the
    rule its own components follow."""
    return checkpointable._check_component(name, components, not_components)
