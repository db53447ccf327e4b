"""Watch and score a trained policy: decentralised execution of a checkpoint's RLModule.

``rllib-altruism evaluate CHECKPOINT`` and ``rllib-altruism render CHECKPOINT`` (and the
comparison, `rllib_altruism.studies.comparison`) run a policy trained by ``train file`` (or ``meta
file``) in this process: no Ray, no EnvRunners. A trained policy's episodes of one task run
side by side as the worlds of one :func:`freeform_reconfig.vector_env` (`evaluate_batched`:
the same episodes as one at a time on :func:`freeform_reconfig.parallel_env`, 5 to 16 times
faster side by side: ``benchmarks/evaluation_speed.py``; the floors, which read a parallel
env, run one at a time).
Each robot acts on its own observation only, through the one shared RLModule (the paper's
decentralised execution); by default an action is the mode of the policy's action distribution
(``stochastic=True`` samples it, as training did).

Checkpoints: `locate_checkpoint` is the one place that knows RLlib's layout. It takes a
trial's folder (its latest ``checkpoint_*``) or an algorithm checkpoint folder; the RLModule is
read with RLlib's ``RLModule.from_checkpoint`` from ``learner_group/learner/rl_module/<id>``,
the env settings from the algorithm's pickled config. Every fault (no such path, not a
checkpoint of ours, an unknown pair, a pairs file or module count the env refuses, an
observation layout the policy was not trained on) raises `EvaluationError`, one line.

Per episode (`EpisodeRecord`): pair, num_modules, seed, the env's episode metrics (congruence,
topological congruence, conflict rate and per-kind rates and counts, reconfiguration time,
success) and the final configuration as one pair of the pairs-file schema
(:func:`freeform_reconfig.write_pairs_file`): ``{"start": final positions, "target": target
slots}``, from which :func:`freeform_reconfig.congruence` recomputes the episode's score.
Summaries are means with 95% confidence intervals (`mean_and_ci`, t distribution).

Observations: a robot's observation is built as in training, by the env-to-module pieces that
append an entry to it, restored from the checkpoint's pipeline (`observation_pieces`, RLlib's
``EnvToModulePipeline.from_checkpoint``): no second copy of the layout. What the pieces read
of the RLModule is served by `ObservedParameters`: for an AltruismPPO checkpoint trained with
``alpha_in_observation`` robot i observes its alpha from the module's state, and a robot
beyond those it holds alphas for (a larger swarm than it trained on) the mean of its alphas:
robot ids are labels, and an unseen robot gets the population's mean altruism; a CoPO policy
observes the mean of the module's LCF distribution for every robot (training drew phi per
robot and episode from that distribution; evaluation runs the policy at its centre,
deterministically, in both action modes). Any other layout (another connector, another
``max_neighbours``) is refused by its size.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pickle
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import freeform_reconfig
from freeform_reconfig import infos
from freeform_reconfig.infos import CONFLICT_KINDS
from freeform_reconfig.policies import FLOOR_POLICIES, floor_policy  # noqa: F401 - re-exported
from rllib_altruism.connectors.alpha_observation import AppendAlphaToObservation
from rllib_altruism.connectors.lcf_observation import AppendLCFToObservation
from rllib_altruism.connectors.neighbour_signals import episode_robot_index
from rllib_altruism.connectors.observation_entry import AppendEntryToObservation
from rllib_altruism.studies.faults import first_line

# ---- what the JSON records per episode ----
EPISODE_METRICS = (
    infos.CONGRUENCE,
    infos.TOPOLOGICAL_CONGRUENCE,
    infos.SUCCESS,
    infos.CONFLICT_RATE,
    *(infos.kind_rate(kind) for kind in CONFLICT_KINDS),
    *(infos.kind_count(kind) for kind in CONFLICT_KINDS),
    # the avoidance measures that do not saturate when every module must move
    infos.CONFLICTS_PER_ATTEMPT,
    infos.CONFLICTS_PER_DIAMETER,
    infos.MOVED_CONFLICT_RATE,
    # how often a module that could hold (and be a pivot) asks to go instead
    infos.GO_REQUEST_RATE,
    # how much of the episode the world stood still at its end (a deterministic policy's stall)
    infos.FROZEN_TAIL,
    *(infos.kind_per_attempt(kind) for kind in CONFLICT_KINDS),
    *(infos.kind_per_diameter(kind) for kind in CONFLICT_KINDS),
    *(infos.moved_kind_rate(kind) for kind in CONFLICT_KINDS),
    infos.RECONFIGURATION_TIME,
)
# Summarised in the printed table (the rest are in the JSON).
TABLE_METRICS = (
    infos.CONGRUENCE,
    infos.TOPOLOGICAL_CONGRUENCE,
    infos.SUCCESS,
    infos.CONFLICT_RATE,
    infos.CONFLICTS_PER_ATTEMPT,
    infos.MOVED_CONFLICT_RATE,
    infos.GO_REQUEST_RATE,
    infos.FROZEN_TAIL,
    *(infos.kind_count(kind) for kind in CONFLICT_KINDS),
    infos.RECONFIGURATION_TIME,
)
CONFIDENCE = 0.95

# RLlib's RLModule ids of our shared policy: the vector path's and the multi-agent path's
# (`NeighbourPPOConfig.module_id`); kept here as text so that reading a checkpoint imports no
# algorithm code.
POLICY_MODULE_IDS = ("default_policy", "shared_policy")
_CHECKPOINT_FOLDER = re.compile(r"^checkpoint_(\d+)$")


# In an algorithm checkpoint: the EnvRunner's env-to-module pipeline (RLlib 2.60's layout).
ENV_TO_MODULE_PIPELINE_DIR = Path("env_runner") / "env_to_module_connector"


# The two ways a policy is evaluated, always both: name -> sample actions (else the mode,
# as a robot deploys it). The deployed mode first.
EVALUATION_MODES = {"deterministic": False, "sampled": True}


class EvaluationError(ValueError):
    """A fault in what evaluate, render or compare was asked to do; its text is one line."""


def mean_and_ci(values: Iterable[float], confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Mean and half-width of its confidence interval (Student's t; 0 for values without
    spread). The half-width of one value is NaN (undefined, not 0); both are NaN for none."""
    from scipy import stats

    values = np.asarray(list(values), dtype=float)
    if not len(values):
        return float("nan"), float("nan")
    mean = float(values.mean())
    if len(values) < 2:
        return mean, float("nan")
    if np.all(values == values[0]):
        return mean, 0.0
    t = stats.t.ppf(0.5 + confidence / 2, len(values) - 1)
    return mean, float(t * stats.sem(values))


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CheckpointLayout:
    """Where the parts of one algorithm checkpoint are.

    Attributes:
        algorithm_dir: The algorithm checkpoint folder (``checkpoint_000009``).
        module_dir: The shared policy's RLModule checkpoint inside it.
        module_id: Its RLModule id (one of `POLICY_MODULE_IDS`).
    """

    algorithm_dir: Path
    module_dir: Path
    module_id: str


def locate_checkpoint(path: str | Path) -> CheckpointLayout:
    """Finds the RLModule of our shared policy in a checkpoint of ``train file``.

    RLlib 2.60's layout (``Algorithm.save_to_path``): an algorithm checkpoint folder holds
    ``rllib_checkpoint.json``, ``class_and_ctor_args.pkl`` (the algorithm class and its config
    state) and ``learner_group/learner/rl_module/<module_id>/`` (the RLModule's own
    checkpoint, readable by ``RLModule.from_checkpoint``; the EnvRunner part of the checkpoint
    holds no RLModule). A Tune trial folder holds ``checkpoint_<n>`` folders; the one with the
    highest ``n`` (the latest) is taken.

    Args:
        path: A trial folder or an algorithm checkpoint folder.

    Raises:
        EvaluationError: If ``path`` is missing or is not such a folder.
    """
    path = Path(path)
    if not path.exists():
        raise EvaluationError(f"{path}: no such file or directory")
    if not path.is_dir():
        raise EvaluationError(f"{path}: not a folder (give a trial or a checkpoint folder)")
    algorithm_dir = path
    if not (path / "rllib_checkpoint.json").is_file():
        numbered = [
            (int(match.group(1)), child)
            for child in path.iterdir()
            if child.is_dir() and (match := _CHECKPOINT_FOLDER.match(child.name))
        ]
        if not numbered:
            raise EvaluationError(
                f"{path}: not a checkpoint of rllib-altruism train file: neither an algorithm "
                "checkpoint (rllib_checkpoint.json) nor a trial folder with checkpoint_* folders"
            )
        algorithm_dir = max(numbered)[1]
    modules = algorithm_dir / "learner_group" / "learner" / "rl_module"
    found = [module_id for module_id in POLICY_MODULE_IDS if (modules / module_id).is_dir()]
    if not found:
        present = (
            sorted(p.name for p in modules.iterdir() if p.is_dir()) if modules.is_dir() else []
        )
        raise EvaluationError(
            f"{algorithm_dir}: not a checkpoint of an rllib-altruism algorithm: no RLModule "
            f"{' or '.join(POLICY_MODULE_IDS)} under learner_group/learner/rl_module "
            f"(found {sorted(present) or 'none'})"
        )
    return CheckpointLayout(algorithm_dir, modules / found[0], found[0])


# ---------------------------------------------------------------------------------------------
# The policy
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainedPolicy:
    """The shared RLModule of a checkpoint, acting for every robot on its own observation.

    Build one with `load_policy`. Calling it maps a parallel env's observation dict to an
    action dict (one batched forward pass over the robots; no robot sees another's input).

    Attributes:
        module: The RLModule (torch, eval mode).
        algorithm: The algorithm's registered name (``"IPPO"``...).
        env_config: The ``env_config`` it was trained with.
        layout: Where it was read from.
        stochastic: Sample actions instead of taking the distribution's mode.
        observation_pieces: The env-to-module pieces of the checkpoint's pipeline that append
            an entry to each robot's observation (`observation_pieces`), in their order: the
            same code that built the observations in training builds them here, fed with
            `ObservedParameters` (see the module docstring).
    """

    module: Any
    algorithm: str
    env_config: dict[str, Any]
    layout: CheckpointLayout | None
    stochastic: bool = False
    observation_pieces: list = dataclasses.field(default_factory=list)

    @property
    def observation_size(self) -> int:
        return int(np.prod(self.module.observation_space.shape))

    @property
    def alpha_observed(self) -> bool:
        """The policy reads ``[obs_i, alpha_i]`` (AltruismPPO's ``alpha_in_observation``)."""
        return any(isinstance(p, AppendAlphaToObservation) for p in self.observation_pieces)

    @property
    def lcf_observed(self) -> bool:
        """The policy reads ``[obs_i, phi]`` (CoPO)."""
        return any(isinstance(p, AppendLCFToObservation) for p in self.observation_pieces)

    def reseed(self, seed: int) -> None:
        """Seeds the sampling of actions (`evaluate` does before each episode, so that a
        sampled episode is the same whenever its seed is). torch's global generator: the
        distributions of RLlib sample from it."""
        if self.stochastic:
            import torch

            torch.manual_seed(seed)

    def __call__(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        agents = list(observations)
        inputs = self._distribution_inputs(self.observed(observations))
        return dict(zip(agents, self._actions(inputs), strict=True))

    def act_on_worlds(
        self, observations: np.ndarray, entries: np.ndarray, generator_states: list | None
    ) -> np.ndarray:
        """The actions of B worlds' robots at once: what calling the policy on each world's
        observation dict gives, world by world, in one forward pass over all their rows.

        Args:
            observations: (B, N, size) the env's observations (a vector env's, by world).
            entries: (N, k) what the checkpoint's observation pieces append to robot i's
                observation (`appended_entries`: constant per robot in evaluation).
            generator_states: When sampling, world b's torch generator state, which its
                rows draw from and which is replaced by the state after the draw (so world b's
                draws are those of `reseed` and one call per step, whatever its batchmates);
                None for the mode.

        Returns:
            (B, N, action size) float32.
        """
        worlds, robots = observations.shape[:2]
        rows = observations.reshape(worlds * robots, -1)
        if entries.shape[1]:
            rows = np.concatenate([rows, np.tile(entries, (worlds, 1))], axis=1, dtype=rows.dtype)
        inputs = self._distribution_inputs(rows)
        if not self.stochastic:
            return self._actions(inputs).reshape(worlds, robots, -1)
        import torch

        actions = []
        for b in range(worlds):
            torch.set_rng_state(generator_states[b])
            actions.append(self._actions(inputs[b * robots : (b + 1) * robots]))
            generator_states[b] = torch.get_rng_state()
        return np.stack(actions)

    def appended_entries(self, num_robots: int) -> np.ndarray:
        """(num_robots, k): the entries the observation pieces append to robot i's
        observation, from `observed` itself (in evaluation they depend on the robot only:
        its alpha, the LCF distribution's mean)."""
        size = int(np.prod(self.module.observation_space.shape)) - len(self.observation_pieces)
        blank = {f"module_{i}": np.zeros(size, np.float32) for i in range(num_robots)}
        return self.observed(blank)[:, size:]

    def _distribution_inputs(self, rows: np.ndarray):
        import torch

        batch = {"obs": torch.as_tensor(rows)}
        with torch.no_grad():
            if self.stochastic:
                return self.module.forward_exploration(batch)["action_dist_inputs"]
            return self.module.forward_inference(batch)["action_dist_inputs"]

    def _actions(self, inputs) -> np.ndarray:
        """Rows of distribution inputs -> actions in the action space (sampled from torch's
        global generator, or the mode)."""
        import torch

        with torch.no_grad():
            if self.stochastic:
                dist_class = self.module.get_exploration_action_dist_cls()
                actions = dist_class.from_logits(inputs).sample()
            else:
                dist_class = self.module.get_inference_action_dist_cls()
                actions = dist_class.from_logits(inputs).to_deterministic().sample()
        # RLlib's module-to-env pipeline unsquashes into the action space (here [-1, 1], where
        # that is the identity) and clips what still lies outside.
        space = self.module.action_space
        return np.clip(actions.numpy(), space.low, space.high).astype(np.float32)

    def observed(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        """The robots' observations as the policy reads them, one row per agent in order:
        the env's, extended by the checkpoint's observation pieces."""
        rows = [np.asarray(observations[agent]) for agent in observations]
        if not self.observation_pieces:
            return np.stack(rows)
        from ray.rllib.env.single_agent_episode import SingleAgentEpisode

        # One fresh episode per robot: the pieces extend its only observation. Agent
        # "module_<i>" is robot i (the pieces read it from the agent id).
        episodes = []
        for agent, row in zip(observations, rows, strict=True):
            episode = SingleAgentEpisode(agent_id=agent)
            episode.add_env_reset(observation=row)
            episodes.append(episode)
        robots = [episode_robot_index(episode) for episode in episodes]
        parameters = ObservedParameters(self.module, num_robots=max(robots) + 1)
        space = gym.spaces.Box(-np.inf, np.inf, rows[0].shape, rows[0].dtype)
        for piece in self.observation_pieces:
            piece.input_observation_space = space  # one robot's, whatever the swarm's size
            piece(rl_module=parameters, batch={}, episodes=episodes, explore=False)
            space = piece.observation_space
        return np.stack([np.asarray(episode.get_observations(-1)) for episode in episodes])

    def observed_alphas(self, robots: list[int]) -> np.ndarray:
        """Each robot's alpha as the policy observes it (`ObservedParameters.get_alpha`)."""
        alpha = ObservedParameters(self.module, num_robots=max(robots) + 1).get_alpha()
        return alpha[np.asarray(robots)].astype(np.float32)

    def check_env(self, env, where: str) -> None:
        """Refuses an env whose observations the policy was not trained on (one line)."""
        env_size = int(np.prod(env.observation_space(env.possible_agents[0]).shape))
        given = env_size + len(self.observation_pieces)
        if given != self.observation_size:
            appended = " plus alpha" if self.alpha_observed else ""
            appended += " plus the LCF" if self.lcf_observed else ""
            raise EvaluationError(
                f"{where}: the policy expects observations of {self.observation_size} entries "
                f"but the env gives {env_size}{appended} (max_neighbours={env.max_neighbours}): "
                "it was trained on another observation layout, which evaluate does not rebuild"
            )


class ObservedParameters:
    """What the observation pieces read of the RLModule, as evaluation serves it.

    * ``get_alpha()``: the module's alpha of each robot, and for a robot beyond those it holds
      alphas for, the mean of those (robot ids are labels; an unseen robot gets the
      population's mean altruism);
    * ``lcf_mean_std()``: the LCF distribution's mean with no spread, so the LCF piece's draw
      is its mean: evaluation runs a CoPO policy at the distribution's centre,
      deterministically, in both action modes.
    """

    def __init__(self, module: Any, *, num_robots: int):
        self.module = module
        self.num_robots = num_robots

    def unwrapped(self) -> ObservedParameters:
        return self

    def get_alpha(self) -> np.ndarray:
        alpha = np.asarray(self.module.get_alpha())
        robots = np.arange(max(self.num_robots, len(alpha)))
        known = robots < len(alpha)
        mean = float(alpha.mean())
        return np.where(known, alpha[np.minimum(robots, len(alpha) - 1)], mean).astype(np.float32)

    def lcf_mean_std(self) -> tuple[float, float]:
        mean, _ = self.module.lcf_mean_std()
        return float(mean), 0.0


def observation_pieces(algorithm_dir: Path) -> list:
    """The pieces of the checkpoint's env-to-module pipeline (RLlib's
    ``EnvToModulePipeline.from_checkpoint``) that append an entry to each robot's observation
    (`AppendEntryToObservation`: AltruismPPO's alpha, CoPO's LCF), in their order.

    Raises:
        EvaluationError: If the checkpoint holds no pipeline RLlib can restore.
    """
    from ray.rllib.connectors.env_to_module import EnvToModulePipeline

    folder = algorithm_dir / ENV_TO_MODULE_PIPELINE_DIR
    try:
        # Absolute: RLlib 2.60 reads the folder through pyarrow (see `load_policy`).
        pipeline = EnvToModulePipeline.from_checkpoint(folder.absolute())
    except Exception as error:  # noqa: BLE001 -- a broken checkpoint, in one line
        raise EvaluationError(
            f"{folder}: RLlib cannot load the env-to-module pipeline: {type(error).__name__}: "
            f"{first_line(error)}"
        ) from None
    return [piece for piece in pipeline.connectors if isinstance(piece, AppendEntryToObservation)]


def load_policy(checkpoint: str | Path, *, stochastic: bool = False) -> TrainedPolicy:
    """Loads the shared policy of a ``train file`` checkpoint into this process.

    Raises:
        EvaluationError: If the checkpoint cannot serve (see `locate_checkpoint`), or it is
            not of one of our algorithms, or it was trained on another env.
    """
    import rllib_altruism  # registers our classes, which the checkpoint's pickles name

    layout = locate_checkpoint(checkpoint)
    algorithm_class, config = _algorithm_class_and_config(layout)
    ours = {cls: name for name, cls in rllib_altruism.ALGORITHMS.items()}
    name = next((ours[c] for c in algorithm_class.__mro__ if c in ours), None)
    if name is None:
        raise EvaluationError(
            f"{layout.algorithm_dir}: a checkpoint of {algorithm_class.__name__}, not of an "
            f"rllib-altruism algorithm ({', '.join(rllib_altruism.ALGORITHMS)})"
        )
    env = config.get("env")
    if env != freeform_reconfig.ENV_NAME:
        raise EvaluationError(
            f"{layout.algorithm_dir}: trained on env {env!r}, not {freeform_reconfig.ENV_NAME}"
        )
    if config.get("_env_to_module_connector") is not None:
        raise EvaluationError(
            f"{layout.algorithm_dir}: its config adds env-to-module connector pieces; evaluate "
            "feeds the env's observations unchanged and cannot rebuild them"
        )
    from ray.rllib.core.rl_module.rl_module import RLModule

    try:
        # Absolute: RLlib 2.60 reads the folder through pyarrow, which refuses a relative
        # path ("URI has empty scheme").
        module = RLModule.from_checkpoint(layout.module_dir.absolute())
    except Exception as error:  # noqa: BLE001 -- a broken checkpoint, in one line
        raise EvaluationError(
            f"{layout.module_dir}: RLlib cannot load the RLModule: {type(error).__name__}: "
            f"{first_line(error)}"
        ) from None
    module.eval()
    env_config = dict(config.get("env_config") or {})
    pieces = observation_pieces(layout.algorithm_dir)
    return TrainedPolicy(module, name, env_config, layout, stochastic, pieces)


def _algorithm_class_and_config(layout: CheckpointLayout) -> tuple[type, dict[str, Any]]:
    """The algorithm class and its config state, from the checkpoint's constructor pickle
    (``Algorithm.get_ctor_args_and_kwargs``: ``((config.get_state(),), {})``)."""
    source = layout.algorithm_dir / "class_and_ctor_args.pkl"
    try:
        with open(source, "rb") as stream:
            ctor = pickle.load(stream)
        algorithm_class = ctor["class"]
        (config,) = ctor["ctor_args_and_kwargs"][0]
        if not isinstance(algorithm_class, type) or not isinstance(config, dict):
            raise TypeError("unexpected contents")
    except FileNotFoundError:
        raise EvaluationError(f"{layout.algorithm_dir}: no class_and_ctor_args.pkl") from None
    except Exception as error:  # noqa: BLE001 -- any unreadable pickle is one fault
        raise EvaluationError(
            f"{source}: cannot read the algorithm and its config: {first_line(error)}"
        ) from None
    return algorithm_class, config


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class EpisodeRecord:
    """One evaluation episode: what it ran and what it reached."""

    pair: str
    num_modules: int
    seed: int
    metrics: dict[str, float]
    # The final configuration as one pair of the pairs-file schema: start = final positions,
    # target = the target slots as placed in the world (row i: module i's slot).
    final_configuration: dict[str, list[list[float]]]

    def to_json(self) -> dict[str, Any]:
        return {
            "pair": self.pair,
            "num_modules": self.num_modules,
            "seed": self.seed,
            **{key: self.metrics[key] for key in EPISODE_METRICS if key in self.metrics},
            "final_configuration": self.final_configuration,
        }


@dataclasses.dataclass(frozen=True)
class Task:
    """What to evaluate on: env keyword arguments (pair, pairs_file, num_modules, ...)."""

    pair: str
    env_kwargs: dict[str, Any]


def evaluation_tasks(
    env_config: dict[str, Any],
    *,
    pairs: Sequence[str] | None = None,
    pairs_file: str | None = None,
    num_modules: int | None = None,
    max_steps: int | None = None,
) -> list[Task]:
    """The pairs to run, each with its env's keyword arguments: the training env's settings
    (``env_config``) with the pair, pairs file, module count and episode length replaced.

    Without ``pairs``: every pair of ``pairs_file`` (at its pairs' module count unless
    ``num_modules`` says otherwise); else the training pairs at the training module count, or
    random pairs at another one.

    Raises:
        EvaluationError: If the env refuses the settings (an unknown pair, an invalid pairs
            file, a module count the pairs do not have).
    """
    base = {k: v for k, v in env_config.items() if k not in ("render_mode", "num_envs")}
    trained_modules = int(base.get("num_modules", 12))
    if num_modules is not None:
        base["num_modules"] = num_modules
    if max_steps is not None:
        base["max_steps"] = max_steps
    if pairs_file is not None:
        base["pairs_file"] = str(pairs_file)
        try:
            from_file = freeform_reconfig.load_pairs_file(pairs_file)
        except ValueError as error:
            raise EvaluationError(first_line(error)) from None
        pairs = pairs or list(from_file)
        sizes = {from_file[name][0].num_modules for name in pairs if name in from_file}
        if num_modules is None and len(sizes) == 1:
            base["num_modules"] = sizes.pop()  # the file's pairs say how many modules
    elif not pairs:
        trained = base.get("pair")
        if num_modules is not None and num_modules != trained_modules:
            pairs = [freeform_reconfig.RANDOM_PAIR]
        elif trained is None:
            pairs = [freeform_reconfig.DEFAULT_PAIR if trained_modules == 12 else "random"]
        else:
            pairs = [trained] if isinstance(trained, str) else list(trained)
    tasks = [Task(name, base | {"pair": name}) for name in pairs]
    for task in tasks:  # the env's own checks, before any episode runs
        make_env(task).close()
    return tasks


def make_env(task: Task, **extra):
    """The parallel env of a task; the env's refusal is an `EvaluationError`."""
    try:
        return freeform_reconfig.parallel_env(**task.env_kwargs, **extra)
    except (ValueError, TypeError) as error:
        raise EvaluationError(first_line(error)) from None


def run_episode(env, policy: Callable, seed: int, *, on_step: Callable | None = None) -> dict:
    """One episode from ``reset(seed=seed)``; returns the last step's ``episode_metrics``.
    ``on_step(env)`` is called after the reset and after every step."""
    observations, _ = env.reset(seed=seed)
    if on_step is not None:
        on_step(env)
    metrics: dict = {}
    while env.agents:
        observations, _, _, _, infos = env.step(policy(observations))
        if on_step is not None:
            on_step(env)
        metrics = next(iter(infos.values())).get("episode_metrics", metrics)
    return metrics


def record_policy_episode(env, policy, path, *, seed: int, fps: int | None = None) -> dict:
    """One `run_episode` of ``policy`` on ``env`` (``render_mode="rgb_array"``) written to
    ``path`` (GIF or MP4) with a fixed camera, one frame for the start and one per step, each
    captioned with the step's congruence and the conflicts so far; returns the metrics."""
    from freeform_reconfig.render import Renderer, fixed_bounds, write_movie

    counts = np.zeros(len(CONFLICT_KINDS), dtype=int)
    frames: list[np.ndarray] = []
    renderer: list[Renderer] = []  # the episode's, made once the reset placed the modules

    def draw(env) -> None:
        if env.steps == 0:
            counts[:] = 0
            renderer[:] = [Renderer(fixed_bounds(env))]
        counts[:] += env.last_conflicts.sum(axis=0)
        score = freeform_reconfig.congruence(env.configuration(), env.target_configuration())
        conflicts = ", ".join(f"{k} {n}" for k, n in zip(CONFLICT_KINDS, counts, strict=True))
        caption = f"congruence {score.congruence:.2f}   conflicts: {conflicts}"
        frames.append(renderer[0].draw(env, caption))

    metrics = run_episode(env, policy, seed, on_step=draw)
    write_movie(frames, path, fps=fps or env.metadata["render_fps"])
    return metrics


def final_configuration(env) -> dict[str, list[list[float]]]:
    """The env's configuration and target as one pair of the pairs-file schema."""
    return {
        "start": env.configuration().to_list(),
        "target": env.target_configuration().to_list(),
    }


def evaluate(
    policy: Callable,
    tasks: Sequence[Task],
    *,
    episodes: int,
    seed: int = 0,
    progress: bool | None = None,
    check: Callable | None = None,
    batched: bool | None = None,
) -> list[EpisodeRecord]:
    """Runs ``episodes`` episodes of each task, seeds ``seed``, ``seed + 1``, ...

    Args:
        policy: Observation dict -> action dict (a `TrainedPolicy` or a floor policy).
        tasks: From `evaluation_tasks`.
        episodes: Episodes per task.
        seed: The first episode's seed.
        progress: Show a progress bar over episodes on stderr (None: when it is a terminal).
        check: ``check(env, where)`` before a task's first episode (`TrainedPolicy.check_env`).
        batched: Run a task's episodes side by side, as the worlds of one
            :func:`freeform_reconfig.vector_env` (world b: the episode of seed ``seed + b``),
            the policy acting on all their robots in one forward pass (`evaluate_batched`);
            else one episode at a time on a parallel env. The same episodes either way (the
            vector env is the parallel env world by world; the tests hold both paths to it).
            None: batched for a `TrainedPolicy` (floor policies read a parallel env).
    """
    from tqdm import tqdm

    if batched is None:
        batched = isinstance(policy, TrainedPolicy)
    if batched and not isinstance(policy, TrainedPolicy):
        raise EvaluationError(
            f"evaluate: batched evaluation needs a TrainedPolicy, not {type(policy).__name__}"
        )
    records = []
    with (
        one_torch_thread(),
        tqdm(
            total=episodes * len(tasks), desc="evaluate", unit="episode", disable=_no_bar(progress)
        ) as bar,
    ):
        for task in tasks:
            env = make_env(task)
            if check is not None:
                check(env, f"pair {task.pair!r} with {env.num_modules} modules")
            if batched:
                env.close()
                records += evaluate_batched(policy, task, episodes=episodes, seed=seed, bar=bar)
                continue
            for k in range(episodes):
                reseed = getattr(policy, "reseed", None)  # a trained policy's sampling
                if reseed is not None:
                    reseed(seed + k)
                metrics = run_episode(env, policy, seed + k)
                records.append(
                    EpisodeRecord(
                        task.pair, env.num_modules, seed + k, metrics, final_configuration(env)
                    )
                )
                bar.set_postfix_str(task.pair, refresh=False)
                bar.update()
            env.close()
    return records


def evaluate_batched(
    policy: TrainedPolicy, task: Task, *, episodes: int, seed: int = 0, bar=None
) -> list[EpisodeRecord]:
    """The episodes of seeds ``seed`` ... ``seed + episodes - 1`` of one task, as the worlds of
    one vector env (which seeds world b as ``parallel_env(...).reset(seed=seed + b)``),
    stepped together until each has ended once: `evaluate`'s records, in seed order.

    Why: the per-episode cost of the parallel env and of a 12-row forward pass dominates an
    evaluation; B worlds step at a fraction of B times one world's cost, and one forward pass
    serves all their robots. A sampling policy draws world b's actions from a torch generator
    seeded ``seed + b`` at the reset (as `TrainedPolicy.reseed` then one call per step would):
    each episode is the one the one-at-a-time path runs. torch's global generator is restored
    afterwards.
    """
    import torch

    try:
        env = freeform_reconfig.vector_env(num_worlds=episodes, **task.env_kwargs)
    except (ValueError, TypeError) as error:
        raise EvaluationError(first_line(error)) from None
    robots = env.num_modules
    entries = policy.appended_entries(robots)
    found: dict[int, EpisodeRecord] = {}
    with torch.random.fork_rng(devices=[]):
        states = None
        if policy.stochastic:
            states = []
            for b in range(episodes):
                torch.manual_seed(seed + b)
                states.append(torch.get_rng_state())
        observations, _ = env.reset(seed=seed)
        while len(found) < episodes:
            by_world = observations.reshape(episodes, robots, -1)
            running = [b for b in range(episodes) if b not in found]
            actions = np.zeros((episodes, robots, env.single_action_space.shape[0]), np.float32)
            running_states = None if states is None else [states[b] for b in running]
            actions[running] = policy.act_on_worlds(by_world[running], entries, running_states)
            if states is not None:
                for b, state in zip(running, running_states, strict=True):
                    states[b] = state
            observations, _, _, _, step_infos = env.step(actions.reshape(env.num_envs, -1))
            metrics = step_infos.get(infos.EPISODE_METRICS)
            if metrics is None:
                continue
            for b in np.flatnonzero(step_infos[f"_{infos.EPISODE_METRICS}"][::robots]):
                if b in found:
                    continue  # a world that ended before and ran on (its next episode)
                values = {
                    key: float(column[b * robots])
                    for key, column in metrics.items()
                    if not key.startswith("_")
                }
                final = {
                    "start": env.configuration(b).to_list(),
                    "target": env.target_configuration(b).to_list(),
                }
                found[b] = EpisodeRecord(task.pair, robots, seed + int(b), values, final)
                if bar is not None:
                    bar.set_postfix_str(task.pair, refresh=False)
                    bar.update()
    env.close()
    return [found[b] for b in range(episodes)]


@contextlib.contextmanager
def one_torch_thread():
    """Torch on one thread for the block: a policy acts on one swarm's rows at a time (12 rows
    through a small MLP), where more threads only wait on each other, and on a loaded
    machine spin against the other processes: with torch's default threads a profile on this
    2-core machine (not committed) found most of an evaluation's time in the forward pass."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def summarise(records: Sequence[EpisodeRecord], metrics=EPISODE_METRICS) -> dict[str, dict]:
    """Per (pair, N) and over all episodes (``"all"``): each metric's mean and 95% CI
    half-width, and the number of episodes."""
    groups: dict[str, list[EpisodeRecord]] = {}
    for record in records:
        groups.setdefault(f"{record.pair}@{record.num_modules}", []).append(record)
    if len(groups) > 1:
        groups["all"] = list(records)
    summary = {}
    for name, group in groups.items():
        entry: dict[str, Any] = {"episodes": len(group)}
        for key in metrics:
            mean, half_width = mean_and_ci(r.metrics[key] for r in group if key in r.metrics)
            entry[key] = {"mean": mean, "ci95": half_width}
        summary[name] = entry
    return summary


def format_table(summary: dict[str, dict], metrics=TABLE_METRICS) -> str:
    """The summary as an aligned text table: mean ± 95% CI half-width per metric."""
    headers = ["pair@N", "episodes", *(_SHORT_NAMES.get(m, m) for m in metrics)]
    rows = [
        [name, str(entry["episodes"])]
        + [_mean_pm(entry[m]["mean"], entry[m]["ci95"], m) for m in metrics]
        for name, entry in summary.items()
    ]
    widths = [max(len(row[i]) for row in [headers, *rows]) for i in range(len(headers))]
    lines = ["  ".join(cell.rjust(width) for cell, width in zip(row, widths, strict=True))
             for row in [headers, *rows]]  # fmt: skip
    return "\n".join(lines)


_SHORT_NAMES = {
    "topological_congruence": "topo_congruence",
    "reconfiguration_time": "time",
    "collision_count": "collisions",
    "loop_count": "loops",
    "break_count": "breaks",
    "conflicts_per_attempt": "conflicts/attempt",
    "moved_conflict_rate": "movers' conflict rate",
    "go_request_rate": "go rate",
    "frozen_tail": "frozen tail",
}


def _mean_pm(mean: float, half_width: float, metric: str) -> str:
    digits = 1 if metric.endswith(("_count", "_time")) else 3
    if half_width != half_width:  # NaN: one value, no interval
        return f"{mean:.{digits}f}±n/a"
    return f"{mean:.{digits}f}±{half_width:.{digits}f}"


def _no_bar(progress: bool | None) -> bool | None:
    return None if progress is None else not progress  # tqdm: None disables off a terminal
