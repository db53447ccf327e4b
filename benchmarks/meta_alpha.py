"""Does meta-learning the altruism factors help, and does it personalise them? AltruismPPO's
alpha regimes side by side.

    python benchmarks/meta_alpha.py [--pairs line_to_U zigzag_to_line seven_pairs]
        [--seeds 0 1 2 3 4] [--fixed-roles | --no-fixed-roles]
        [--regimes fixed_0 fixed_0.5 gradient gradient_shared population population+gradient]
        [--no-obs] [--env-steps 300000] [--population-size 4] [--perturbation-interval 2]
        [--ppo-settings tuned_examples/comparison.yaml] [--train-batch B] [--minibatch M]
        [--epochs E] [--max-steps T] [--num-worlds W] [--role-episodes 3]
        [--out-dir benchmarks/results/meta_alpha_roles]

Tasks (``--pairs``): each entry is one task, trained as one run: a library pair
(``line_to_U``), a multi-pair set drawn from at every reset, named (``seven_pairs``: the
comparison's seven training pairs, `MULTI_PAIR_TASKS`) or written out with ``+``
(``line_to_U+line_to_L``). The episode length is the longest of the task's pairs'
(`floors.max_steps_of`) unless ``--max-steps`` sets it.

Roles. alpha is indexed by robot id, so it can only be personalised to a role that a robot id
keeps. ``--fixed-roles`` (the default) trains with the env's ``reassign_slots=False``: each
robot keeps the slot of the first placement for the whole episode, and on a single pair (whose
placement is deterministic) robot i has the same role in every episode and every seed.
``--no-fixed-roles`` re-shares the free slots after every step, as the env's default and the
comparison do (a robot's slot, and so its role, changes within an episode).

Regimes, each on every task and seed with the same budget of ``--env-steps`` world steps
(one step of all N robots of one world):

| regime                  | alpha at the start             | moved by                          |
|-------------------------|--------------------------------|-----------------------------------|
| ``fixed_0``             | 0 for every robot (no altruism) | nothing                          |
| ``fixed_0.5``           | 0.5 for every robot            | nothing                           |
| ``gradient``            | 0.5                            | the in-Learner meta step          |
| ``gradient_shared``     | 0.5                            | the meta step, one alpha for all  |
| ``population``          | 0.5, ``--population-size`` members | Tune PBT (`studies.meta`) |
| ``population+gradient`` | as ``population``              | PBT and the meta step             |

``gradient_shared`` trains with ``alpha_sharing="shared"`` (all robots step along the mean
of their meta-gradients, so they keep one alpha). ``gradient`` against it separates
personalisation from meta-learned altruism as such: both take the same meta-gradient, one
per robot, the other its mean over the robots. The regimes whose alpha moves also run with
alpha in the observation (``+obs``: `AltruismPPOConfig.training(alpha_in_observation=True)`);
with a fixed, shared alpha the appended entry is a constant, so the fixed regimes run
without it.

PPO settings: the comparison's (``--ppo-settings``, default ``tuned_examples/comparison.yaml``:
its ``config:`` block's batch, minibatch, epochs, learning rate, entropy and clip
coefficients, gamma, lambda, value-loss weight and model; the IPPO search's best, which the
comparison uses for all four algorithms), so that the regimes are judged at the PPO that the
comparison's rows train with; ``--train-batch``, ``--minibatch`` and ``--epochs`` override
the file's. Sampling as the comparison's trials sample: a single run with the file's
EnvRunners (the comparison's one remote EnvRunner: sampling and learning in two processes,
two CPUs), a population's members with the EnvRunner in their own process (one CPU each, so
that members run side by side); the family's worlds per EnvRunner unless ``--num-worlds``
sets them.

Fair budgets: a population shares ``--env-steps`` among its members (``env_steps /
population_size`` each, the population's steps summed equal a single run's); the table
"at equal total env steps" compares the population's best member (by eq. (4)) at its last
iteration with the single runs at theirs; the table "at equal steps per member" compares it
with the single runs at ``env_steps / population_size`` world steps.

A run's level is the mean of its last `FINAL_ITERATIONS` iterations' episode metrics
(`rllib_altruism.callbacks`): global return (eq. (4)), congruence, conflict rate (and
collision, loop, break rates) and reconfiguration time; the tables give means with 95%
confidence intervals over seeds (a seed is one unit).

Personalisation (what the analysis can and cannot claim). After training, each run's policy
(a population's best member: its last checkpoint) plays ``--role-episodes`` episodes with
sampled actions on each pair of its task, with the training env settings, and each robot's
role is read from the env: done at reset (``env.done_mask`` right after ``reset``), its start
distance to its slot, and the share of episodes in which it ever moved. A robot done at reset
has no row that trains the policy or alpha, so its alpha never gets a signal: it is left out
of every per-robot claim (on a multi-pair task: a robot done at reset on every pair of the
task; its start distance is the mean over the pairs, it moved if it moved on any). Over the
robots in play, per seed: the spread of the final alphas (their standard deviation), the
Spearman rank correlation of final alpha with start distance, the gap in mean alpha between
robots that moved and robots in play that never did, and, across seeds, whether the same
robots get the high alphas (the mean Spearman correlation of the robots' alphas between two
seeds, against relabelling the robots within each seed at random). Spread alone does not show
personalisation (per-robot meta-gradient noise spreads alphas too); a role consistency across
seeds does. Means over seeds carry t and bootstrap 95% intervals; p-values (one-sample t
tests over seeds, the permutation test) are Holm-corrected over the table, the uncorrected
ones beside. The level contrasts (global return, congruence) of ``gradient`` against
``gradient_shared``, ``fixed_0.5`` and ``fixed_0`` are paired by seed (a paired t test,
Holm over the table), with the standardised mean difference d_z.

Resumable: each finished run is written at once to
``OUT_DIR/runs/<task>__<roles>__<regime>__seed<k>.json`` and a rerun skips the runs found
there (refusing one made with another budget); ``meta_alpha.json`` (all runs and the
summary), ``meta_alpha.md`` and ``meta_alpha_alpha.png`` (every robot's alpha over training,
for the regimes whose alpha moves, first seed) are rewritten from the run files at the end of
every run. Run files of the version before tasks and roles (``<pair>__<regime>__seed<k>``) are
read as single-pair tasks with re-shared roles and without role data.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import ray
import torch
import yaml
from floors import max_steps_of  # benchmarks/floors.py, beside this script
from scipy import stats

import freeform_reconfig
import rllib_altruism
from rllib_altruism import AltruismPPOConfig
from rllib_altruism.callbacks import (
    ALPHA_METRICS_KEY,
    ALPHA_PER_ROBOT_PREFIX,
    BREAK_RATE,
    COLLISION_RATE,
    CONFLICT_RATE,
    CONGRUENCE,
    GLOBAL_RETURN,
    LOOP_RATE,
    NUM_WORLD_STEPS_SAMPLED_LIFETIME,
    RECONFIGURATION_TIME,
    SUCCESS,
)
from rllib_altruism.mixing import ALPHA_PERSONAL, ALPHA_SHARED
from rllib_altruism.studies.evaluation import load_policy, mean_and_ci, run_episode
from rllib_altruism.studies.launch import start_local_ray
from rllib_altruism.studies.meta import GLOBAL_RETURN_METRIC, MetaSettings, run_population
from rllib_altruism.studies.statistics import bootstrap_ci, holm

NUM_MODULES = 12  # the library pairs' size
# Multi-pair tasks by name: the comparison's seven training pairs
# (tuned_examples/comparison.yaml), trained as one task, a pair drawn at every reset.
MULTI_PAIR_TASKS = {
    "seven_pairs": (
        "line_to_U",
        "zigzag_to_line",
        "square_to_blob",
        "stairs_to_line",
        "line_to_ring",
        "blob_to_line",
        "line_to_L",
    ),
}
TASK_PAIR_SEPARATOR = "+"  # "line_to_U+line_to_L": a multi-pair task written out
# Pairs where many robots must move (hold-still congruence 0.50 or less), so that what one
# robot's move costs the others can show in the global return that alpha is judged on; and
# the comparison's multi-pair setting.
DEFAULT_TASKS = ("line_to_U", "zigzag_to_line", "seven_pairs")
# The minimum for an ablation that can detect personalisation (issue 20, point 5).
DEFAULT_SEEDS = (0, 1, 2, 3, 4)
DEFAULT_ENV_STEPS = 300_000
REGIMES = (
    "fixed_0",
    "fixed_0.5",
    "gradient",
    "gradient_shared",
    "population",
    "population+gradient",
)
# Regimes whose alphas differ between robots or change over time: alpha in the observation
# is information there (with a fixed shared alpha it is a constant entry).
OBSERVATION_REGIMES = ("gradient", "gradient_shared", "population", "population+gradient")
META_STEP_REGIMES = ("gradient", "gradient_shared")
SHARED_ALPHA_REGIMES = ("gradient_shared",)
OBS_SUFFIX = "+obs"
FIXED_ROLES, RESHARED_ROLES = "fixed_roles", "reshared_roles"  # file names and tables
METRICS = (
    GLOBAL_RETURN,
    CONGRUENCE,
    CONFLICT_RATE,
    COLLISION_RATE,
    LOOP_RATE,
    BREAK_RATE,
    RECONFIGURATION_TIME,
    SUCCESS,
)
TABLE_METRICS = (
    (GLOBAL_RETURN, "global return"),
    (CONGRUENCE, "congruence"),
    (CONFLICT_RATE, "conflicts"),
    (COLLISION_RATE, "collisions"),
    (LOOP_RATE, "loops"),
    (BREAK_RATE, "breaks"),
    (RECONFIGURATION_TIME, "reconf. time"),
)
# The level contrasts, paired by seed: personalisation (per robot against shared), then
# meta-learned altruism against a fixed one, then altruism against none.
CONTRASTS = (
    ("gradient", "gradient_shared"),
    ("gradient+obs", "gradient_shared+obs"),
    ("gradient", "fixed_0.5"),
    ("gradient_shared", "fixed_0.5"),
    ("gradient", "fixed_0"),
    ("gradient_shared", "fixed_0"),
    ("fixed_0.5", "fixed_0"),
)
CONTRAST_METRICS = ((GLOBAL_RETURN, "global return"), (CONGRUENCE, "congruence"))
# A run's level: the mean of its last iterations (one iteration's episodes are few).
FINAL_ITERATIONS = 3
# Where the PPO settings come from (see the module docstring), and which of its ``config:``
# keys are PPO's learning settings; `SAMPLING_KEY` is the one sampling setting read from it.
PPO_SETTINGS_FILE = Path(__file__).resolve().parent.parent / "tuned_examples" / "comparison.yaml"
PPO_SETTING_KEYS = (
    "train_batch_size_per_learner",
    "minibatch_size",
    "num_epochs",
    "lr",
    "entropy_coeff",
    "clip_param",
    "gamma",
    "lambda",
    "vf_loss_coeff",
    "model_config",
)
SAMPLING_KEY = "num_env_runners"
# The command-line overrides of those settings: option attribute -> config key.
PPO_OVERRIDES = {
    "train_batch": "train_batch_size_per_learner",
    "minibatch": "minibatch_size",
    "epochs": "num_epochs",
}
# The settings of run files written before ``--ppo-settings`` (they recorded these keys).
LEGACY_SETTING_KEYS = {
    "train_batch_size": "train_batch_size_per_learner",
    "minibatch_size": "minibatch_size",
    "num_epochs": "num_epochs",
    "lr": "lr",
}
INITIAL_ALPHA = 0.5
DEFAULT_META_LR = 0.01
# Role episodes after training: enough to see which robots ever move under sampled actions
# (a robot in play that moved in none of them is called a stayer), few enough to cost
# seconds beside minutes of training.
DEFAULT_ROLE_EPISODES = 3
# Their episode seeds, far from any seed a training run uses for its worlds.
ROLE_EPISODE_SEED = 1_000_000
# Relabellings of the robots within each seed for the cross-seed agreement's p-value.
AGREEMENT_PERMUTATIONS = 4999


def regime_names(regimes) -> list[str]:
    """The regimes to run, with their ``+obs`` twins where alpha in the observation applies."""
    names = []
    for regime in regimes:
        names.append(regime)
        if regime in OBSERVATION_REGIMES:
            names.append(regime + OBS_SUFFIX)
    return names


def pairs_of(task: str) -> tuple[str, ...]:
    """The library pairs of a task: one pair, a named multi-pair set, or pairs joined by '+'."""
    if task in MULTI_PAIR_TASKS:
        return MULTI_PAIR_TASKS[task]
    pairs = tuple(task.split(TASK_PAIR_SEPARATOR))
    for pair in pairs:
        if pair not in freeform_reconfig.PAIRS:
            raise ValueError(
                f"task {task!r}: {pair!r} is not a library pair (roles need a fixed placement, "
                f"so random pairs are out); a task is a pair of {list(freeform_reconfig.PAIRS)}, "
                f"pairs joined by {TASK_PAIR_SEPARATOR!r}, or one of {list(MULTI_PAIR_TASKS)}"
            )
    return pairs


def ppo_settings_of(path: Path) -> dict:
    """The PPO learning settings of a comparison file's ``config:`` block (see
    `PPO_SETTING_KEYS`); ValueError naming the file if it has none."""
    try:
        block = (yaml.safe_load(Path(path).read_text()) or {}).get("config")
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"--ppo-settings {path}: cannot read it: {error}") from None
    if not isinstance(block, dict):
        raise ValueError(f"--ppo-settings {path}: no config: block with PPO settings")
    return {key: copy.deepcopy(block[key]) for key in PPO_SETTING_KEYS if key in block}


def env_runners_of(path: Path) -> int:
    """The comparison file's EnvRunners per trial (RLlib's default of 2 if it sets none)."""
    block = yaml.safe_load(Path(path).read_text())["config"]
    return int(block.get(SAMPLING_KEY, AltruismPPOConfig().num_env_runners))


def ppo_settings(args) -> dict:
    """This invocation's PPO settings: the file's, with the command line's overrides."""
    settings = ppo_settings_of(args.ppo_settings)
    for option, key in PPO_OVERRIDES.items():
        if getattr(args, option) is not None:
            settings[key] = getattr(args, option)
    return settings


def env_config_of(task: str, *, fixed_roles: bool, max_steps: int | None = None) -> dict:
    """The env settings of a task: its pair(s), the longest of its pairs' step limits."""
    pairs = pairs_of(task)
    return {
        "num_modules": NUM_MODULES,
        "pair": pairs[0] if len(pairs) == 1 else list(pairs),
        "max_steps": max_steps or max(max_steps_of(pair) for pair in pairs),
        "reassign_slots": not fixed_roles,
    }


def base_config(
    args,
    task: str,
    regime: str,
    seed: int,
    *,
    fixed_roles: bool = False,
    ppo: dict | None = None,
    env_runners: int | None = None,
) -> AltruismPPOConfig:
    """The AltruismPPO config of one run (a population's members share it), with the PPO
    settings ``ppo`` (default: `ppo_settings` of the command line) and ``env_runners``
    EnvRunners (default: a population's members 0, a single run the file's)."""
    base = regime.removesuffix(OBS_SUFFIX)
    initial_alpha = 0.0 if base == "fixed_0" else INITIAL_ALPHA
    settings = ppo_settings(args) if ppo is None else copy.deepcopy(ppo)
    model_config = settings.pop("model_config", None)
    worlds = {} if args.num_worlds is None else {"num_envs_per_env_runner": args.num_worlds}
    if env_runners is None:
        population = base.startswith("population")
        env_runners = 0 if population else env_runners_of(args.ppo_settings)
    config = AltruismPPOConfig()
    config.update_from_dict(settings)  # RLlib's names: "lambda" is lambda_, as in a YAML file
    if model_config is not None:  # a property RLlib's update_from_dict cannot set
        config.rl_module(model_config=model_config)
    return (
        config.environment(
            rllib_altruism.ENV_NAME,
            env_config=env_config_of(task, fixed_roles=fixed_roles, max_steps=args.max_steps),
        )
        .env_runners(num_env_runners=env_runners, **worlds)
        .training(
            initial_alpha=initial_alpha,
            meta_step=base in META_STEP_REGIMES,
            meta_lr=args.meta_lr,
            alpha_in_observation=regime.endswith(OBS_SUFFIX),
            alpha_sharing=ALPHA_SHARED if base in SHARED_ALPHA_REGIMES else ALPHA_PERSONAL,
        )
        .debugging(seed=seed)
    )


def record_of(result: dict) -> dict:
    """One iteration's record from a (nested or Tune-flattened) result dict."""

    def get(key):
        if key in result:
            return result[key]
        node = result
        for part in key.split("/"):
            if not isinstance(node, dict) or part not in node:
                return np.nan
            node = node[part]
        return node

    record = {
        "iteration": int(get("training_iteration")),
        "env_steps": float(get(NUM_WORLD_STEPS_SAMPLED_LIFETIME)),
        "seconds": float(get("time_total_s")),
    }
    for metric in METRICS:
        record[metric] = float(get(f"env_runners/{metric}"))
    record["alpha"] = [
        float(get(f"env_runners/{ALPHA_METRICS_KEY}/{ALPHA_PER_ROBOT_PREFIX}{i}"))
        for i in range(NUM_MODULES)
    ]
    return record


# ---------------------------------------------------------------------------------------------
# Roles: read from the env, with the trained policy acting
# ---------------------------------------------------------------------------------------------


class RoleWatch:
    """`run_episode`'s ``on_step``: reads the robots' roles on one pair from the env, over
    one or more episodes (call `begin_episode` before each)."""

    def __init__(self, num_modules: int):
        self.done_at_reset = np.zeros(num_modules, dtype=bool)
        self.start_distance: np.ndarray | None = None
        self.episodes_moved = np.zeros(num_modules)
        self.episodes = 0
        self._moved = np.zeros(num_modules, dtype=bool)

    def begin_episode(self) -> None:
        self.episodes_moved += self._moved
        self._moved = np.zeros_like(self._moved)
        self.episodes += 1

    def __call__(self, env) -> None:
        if env.steps == 0:
            self.done_at_reset |= env.done_mask
            if self.start_distance is None:
                offsets = env.target_configuration().positions - env.configuration().positions
                self.start_distance = np.linalg.norm(offsets, axis=1)
        self._moved |= env.last_moved

    def roles(self) -> dict:
        moved = self.episodes_moved + self._moved
        return {
            "done_at_reset": self.done_at_reset.tolist(),
            "start_distance": [float(d) for d in self.start_distance],
            "moved_share": (moved / max(self.episodes, 1)).tolist(),
        }


def observed_roles(env_config: dict, policy, episodes: int) -> dict[str, dict]:
    """Per pair of the env config: each robot's role in ``episodes`` episodes of ``policy``.

    Returns:
        ``{pair: {"done_at_reset": [bool] * N, "start_distance": [float] * N,
        "moved_share": [float] * N}}``: done right after some episode's reset
        (``env.done_mask``), the distance to its slot at the first reset (the placement of a
        library pair does not depend on the seed), the share of episodes in which it moved.
    """
    pairs = env_config["pair"]
    roles = {}
    for pair in [pairs] if isinstance(pairs, str) else pairs:
        env = freeform_reconfig.parallel_env(**{**env_config, "pair": pair})
        watch = RoleWatch(env.num_modules)
        for episode in range(episodes):
            watch.begin_episode()
            run_episode(env, policy, ROLE_EPISODE_SEED + episode, on_step=watch)
        roles[pair] = watch.roles()
    return roles


def roles_of_algorithm(algorithm, env_config: dict, episodes: int) -> dict[str, dict]:
    """`observed_roles` of a running algorithm's policy (sampled actions, as it trained)."""
    with tempfile.TemporaryDirectory(prefix="meta_alpha_roles_") as folder:
        algorithm.save_to_path(folder)
        return observed_roles(env_config, load_policy(folder, stochastic=True), episodes)


def task_roles(roles: dict[str, dict]) -> dict[str, np.ndarray]:
    """A task's robots over its pairs: in play (not done at reset on every pair), mean start
    distance, mean moved share, and whether it moved on any pair."""
    done = np.array([r["done_at_reset"] for r in roles.values()], dtype=bool)
    distance = np.array([r["start_distance"] for r in roles.values()], dtype=float)
    moved = np.array([r["moved_share"] for r in roles.values()], dtype=float)
    return {
        "in_play": ~done.all(axis=0),
        "start_distance": distance.mean(axis=0),
        "moved_share": moved.mean(axis=0),
        "mover": (moved > 0).any(axis=0),
    }


# ---------------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------------


def run_single(args, task: str, regime: str, seed: int) -> tuple[list[dict], dict]:
    """One AltruismPPO run in this process until ``--env-steps``; its curve and roles."""
    config = base_config(args, task, regime, seed, fixed_roles=args.fixed_roles)
    algorithm = config.build_algo()
    curve = []
    try:
        while not curve or curve[-1]["env_steps"] < args.env_steps:
            curve.append(record_of(algorithm.train()))
        roles = roles_of_algorithm(algorithm, config.env_config, args.role_episodes)
    finally:
        algorithm.stop()
    return [{"seed": seed, "curve": curve}], roles


def run_members(args, task: str, regime: str, seed: int, storage: Path) -> tuple[list[dict], dict]:
    """A population through Tune's PBT until ``--env-steps / population size`` per member;
    the members' curves and the roles under the best member's last checkpoint."""
    base = regime.removesuffix(OBS_SUFFIX)
    settings = MetaSettings(
        population_size=args.population_size,
        perturbation_interval=args.perturbation_interval,
        meta_step=base == "population+gradient",
        seed=seed,
    )
    per_member = args.env_steps / args.population_size
    config = base_config(
        args, task, regime, seed * args.population_size, fixed_roles=args.fixed_roles
    )
    results = run_population(
        config,
        settings,
        name=f"{task}__{roles_label(args.fixed_roles)}__{regime}__seed{seed}",
        stop={NUM_WORLD_STEPS_SAMPLED_LIFETIME: per_member},
        storage_path=str(storage.resolve()),
        # PBT needs more than 2 kept; at the end: the best member's roles are read from its last
        checkpoint_config={"num_to_keep": 4, "checkpoint_at_end": True},
    )
    if results.errors:
        raise RuntimeError(f"{task} {regime} seed {seed}: a member failed: {results.errors[0]}")
    members, folders = [], []
    for result in results:
        frame = result.metrics_dataframe.sort_values("training_iteration")
        curve = [record_of(row.to_dict()) for _, row in frame.iterrows()]
        # the member's own seed (its first result's config); an exploit copies the clone's
        with open(Path(result.path) / "result.json") as results_file:
            first_seed = json.loads(results_file.readline())["config"]["seed"]
        members.append(
            {"seed": int(first_seed), "seed_at_end": int(result.config["seed"]), "curve": curve}
        )
        folders.append(result.path)  # its latest checkpoint_* is what `load_policy` reads
    best = best_member([level(m["curve"]) for m in members])
    policy = load_policy(folders[best], stochastic=True)
    return members, observed_roles(config.env_config, policy, args.role_episodes)


def roles_label(fixed_roles: bool) -> str:
    return FIXED_ROLES if fixed_roles else RESHARED_ROLES


def run_path(runs_dir: Path, task: str, fixed_roles: bool, regime: str, seed: int) -> Path:
    """Where the run's file is: this version's name, or, for a single pair with re-shared
    roles, the name of the version before tasks and roles if such a file is there (so the
    committed ``results/meta_alpha/`` runs are found by a rerun of their command)."""
    legacy = runs_dir / f"{task}__{regime}__seed{seed}.json"
    if not fixed_roles and legacy.exists():
        return legacy
    return runs_dir / f"{task}__{roles_label(fixed_roles)}__{regime}__seed{seed}.json"


def finished_run(path: Path, env_steps: int, ppo: dict | None = None) -> bool:
    """Whether ``path`` holds this run already; a run file made with another budget or other
    PPO settings (``ppo``, as `ppo_settings` gives them) is refused: its numbers would mix
    with this invocation's in the tables."""
    if not path.exists():
        return False
    run = json.loads(path.read_text())
    found = run["env_steps"]
    if found != env_steps:
        raise ValueError(
            f"{path} was run with --env-steps {found}, this invocation asks for {env_steps}: "
            "use another --out-dir (or the same budget)"
        )
    recorded = recorded_ppo_settings(run.get("settings", {}))
    for key in sorted(set(recorded) & set(ppo or {})):
        if recorded[key] != ppo[key]:
            raise ValueError(
                f"{path} was run with PPO setting {key}={recorded[key]!r}, this invocation "
                f"asks for {ppo[key]!r}: use another --out-dir (or the same settings)"
            )
    return True


def recorded_ppo_settings(settings: dict) -> dict:
    """The PPO settings a run file records (older files: the keys they had)."""
    if "ppo" in settings:
        return settings["ppo"]
    return {new: settings[old] for old, new in LEGACY_SETTING_KEYS.items() if old in settings}


# ---------------------------------------------------------------------------------------------
# Levels and tables
# ---------------------------------------------------------------------------------------------


def level(curve: list[dict], max_env_steps: float | None = None) -> dict | None:
    """Mean of the last `FINAL_ITERATIONS` records up to the first that reaches
    ``max_env_steps`` world steps: the rule by which a population member stops, so a single
    run cut at a member's budget has trained as many steps as the member."""
    points = curve
    if max_env_steps is not None:
        reached = [k for k, p in enumerate(curve) if p["env_steps"] >= max_env_steps - 1e-9]
        points = curve[: reached[0] + 1] if reached else curve
    if not points:
        return None
    last = points[-FINAL_ITERATIONS:]
    out = {m: float(np.nanmean([p[m] for p in last])) for m in METRICS}
    out["env_steps"] = last[-1]["env_steps"]
    return out


def best_member(levels: list[dict]) -> int:
    """The population member with the highest global return (eq. (4)), PBT's ranking."""
    return int(np.nanargmax([lv[GLOBAL_RETURN] for lv in levels]))


def summarise_run(run: dict, population_size: int) -> dict:
    """The run's level at equal total steps and at equal steps per member."""
    members = run["members"]
    levels = [level(m["curve"]) for m in members]
    if len(members) == 1:
        total = levels[0]
        per_member = level(members[0]["curve"], run["env_steps"] / population_size)
        return {"equal_total": total, "equal_per_member": per_member, "best_member": 0}
    best = best_member(levels)
    population_mean = {m: float(np.nanmean([lv[m] for lv in levels])) for m in METRICS}
    return {
        "equal_total": levels[best],
        "equal_per_member": levels[best],
        "best_member": best,
        "population_mean": population_mean,
    }


def normalised(run: dict) -> dict:
    """A run file of any version with ``task``, ``pairs``, ``fixed_roles`` and ``roles``
    (the version before tasks: a single pair, re-shared roles, no role data)."""
    run.setdefault("task", run.get("pair"))
    run.setdefault("pairs", list(pairs_of(run["task"])))
    run.setdefault("fixed_roles", False)
    run.setdefault("roles", None)
    return run


def _group_key(run: dict) -> tuple[str, str]:
    return run["task"], roles_label(run["fixed_roles"])


def plot_alphas(runs: list[dict], path: Path) -> None:
    """Every robot's alpha over training: the regimes whose alpha moves, first seed; robots
    done at reset dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in runs if r["regime"].removesuffix(OBS_SUFFIX) in OBSERVATION_REGIMES]
    if not shown:
        return
    first_seed = min(r["seed"] for r in shown)
    shown = sorted(
        (r for r in shown if r["seed"] == first_seed),
        key=lambda r: (*_group_key(r), _order(r["regime"])),
    )
    columns = min(3, len(shown))
    rows = -(-len(shown) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(5.5 * columns, 3.6 * rows), squeeze=False)
    for ax, run in zip(axes.flat, shown, strict=False):
        best = run["summary"]["best_member"]
        in_play = task_roles(run["roles"])["in_play"] if run["roles"] else None
        for index, member in enumerate(run["members"]):
            steps = [p["env_steps"] for p in member["curve"]]
            alphas = np.array([p["alpha"] for p in member["curve"]])
            if alphas.size == 0:
                continue
            width, shade = (1.2, 1.0) if index == best else (0.5, 0.25)
            for robot in range(alphas.shape[1]):
                excluded = in_play is not None and not in_play[robot]
                ax.plot(
                    steps,
                    alphas[:, robot],
                    color=plt.cm.tab20(robot % 20),
                    linewidth=width,
                    linestyle="--" if excluded else "-",
                    alpha=shade,
                    label=f"robot {robot}" if index == best else None,
                )
        roles = "fixed roles" if run["fixed_roles"] else "re-shared roles"
        ax.set_title(f"{run['task']}, {roles}: {run['regime']} (seed {run['seed']})", fontsize=8)
        ax.set_xlabel("world steps (per member)")
        ax.set_ylabel("alpha")
    for ax in list(axes.flat)[len(shown) :]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        figure.legend(handles, labels, loc="lower center", ncol=12, fontsize=7)
    figure.tight_layout(rect=(0, 0.05, 1, 1))
    figure.savefig(path, dpi=100)
    plt.close(figure)


def table(runs: list[dict], which: str) -> list[dict]:
    """Rows (task, roles, regime): each metric's mean and 95% CI over seeds."""
    rows = []
    keys = sorted({(*_group_key(r), r["regime"]) for r in runs}, key=_row_order)
    for task, roles, regime in keys:
        levels = [
            r["summary"][which]
            for r in runs
            if (*_group_key(r), r["regime"]) == (task, roles, regime)
        ]
        levels = [lv for lv in levels if lv is not None]
        if not levels:
            continue
        row = {"task": task, "roles": roles, "regime": regime, "seeds": len(levels)}
        for metric, _ in TABLE_METRICS:
            row[metric] = mean_and_ci([lv[metric] for lv in levels])
        row["env_steps"] = float(np.mean([lv["env_steps"] for lv in levels]))
        rows.append(row)
    return rows


def _order(regime: str) -> int:
    return regime_names(REGIMES).index(regime) if regime in regime_names(REGIMES) else 99


def _row_order(key: tuple[str, str, str]) -> tuple:
    return key[0], key[1], _order(key[2])


def _half_width(half: float) -> str:
    return "n/a" if half != half else f"{half:.3f}"  # NaN: one seed, no interval


# ---------------------------------------------------------------------------------------------
# Personalisation: per robot, and over the robots in play
# ---------------------------------------------------------------------------------------------


def final_alpha(run: dict) -> np.ndarray:
    """The alphas at the last iteration of the member whose roles were read (a
    population's best, else the run's only member)."""
    member = run["members"][run["summary"]["best_member"]]
    return np.asarray(member["curve"][-1]["alpha"], dtype=float)


def _spearman(first: np.ndarray, second: np.ndarray) -> float:
    """Spearman's rank correlation; NaN when either side has no spread (a shared alpha)."""
    if len(first) < 3 or np.ptp(first) == 0 or np.ptp(second) == 0:
        return float("nan")
    return float(stats.spearmanr(first, second).statistic)


def _over_seeds(values: list[float]) -> dict:
    """Mean over seeds with its t and bootstrap 95% intervals and the one-sample t test's
    two-sided p against 0 (NaN values, undefined on a seed, left out)."""
    values = [v for v in values if v == v]
    mean, half = mean_and_ci(values)
    low, high = bootstrap_ci(values)
    p = float("nan")
    if len(values) >= 2 and np.ptp(values) > 0:
        p = float(stats.ttest_1samp(values, 0.0).pvalue)
    return {
        "n": len(values),
        "mean": mean,
        "ci_half_width": half,
        "bootstrap_ci": [low, high],
        "p": p,
        "positive_seeds": int(sum(v > 0 for v in values)),
    }


def cross_seed_agreement(alphas: np.ndarray, seed: int = 0) -> dict:
    """Whether the same robots get the high alphas in every seed.

    Args:
        alphas: (seeds, robots in play) final alphas.

    Returns:
        ``{"mean_spearman": the mean over pairs of seeds of the Spearman correlation of their
        alphas, "p": the share of random relabellings of the robots within each seed whose
        mean is at least as high (one-sided, plus one: never 0)}``; NaN with fewer than two
        seeds with spread.
    """
    alphas = np.asarray([a for a in alphas if np.ptp(a) > 0])
    if len(alphas) < 2 or alphas.shape[1] < 3:
        return {"mean_spearman": float("nan"), "p": float("nan")}

    def mean_pairwise(rows: np.ndarray) -> float:
        ranks = stats.rankdata(rows, axis=1)
        pairs = itertools.combinations(range(len(rows)), 2)
        return float(np.mean([np.corrcoef(ranks[a], ranks[b])[0, 1] for a, b in pairs]))

    observed = mean_pairwise(alphas)
    rng = np.random.default_rng(seed)
    relabelled = [
        mean_pairwise(np.array([rng.permutation(row) for row in alphas]))
        for _ in range(AGREEMENT_PERMUTATIONS)
    ]
    p = (1 + sum(r >= observed - 1e-12 for r in relabelled)) / (1 + AGREEMENT_PERMUTATIONS)
    return {"mean_spearman": observed, "p": float(p)}


# The personalisation table's tests, Holm-corrected together.
PERSONALISATION_TESTS = (
    "rank_correlation_with_start_distance",
    "mover_minus_stayer_alpha",
    "cross_seed_agreement",
)


def personalisation(runs: list[dict]) -> dict:
    """Per (task, roles, regime) whose alpha moves: the robots excluded (done at reset), each
    robot's role and final alpha over seeds, and the claims over the robots in play."""
    rows, robots = [], []
    with_roles = [
        r
        for r in runs
        if r["roles"] and r["regime"].removesuffix(OBS_SUFFIX) in OBSERVATION_REGIMES
    ]
    keys = sorted({(*_group_key(r), r["regime"]) for r in with_roles}, key=_row_order)
    for task, roles_name, regime in keys:
        group = sorted(
            (r for r in with_roles if (*_group_key(r), r["regime"]) == (task, roles_name, regime)),
            key=lambda r: r["seed"],
        )
        seed_roles = [task_roles(r["roles"]) for r in group]
        # a robot is in play when it is in play in every seed (the placement is fixed, so
        # the seeds agree; a disagreement would leave the robot out, not in)
        in_play = np.logical_and.reduce([sr["in_play"] for sr in seed_roles])
        alphas = np.array([final_alpha(r) for r in group])
        distance = np.mean([sr["start_distance"] for sr in seed_roles], axis=0)
        spreads, rank_correlations, mover_gaps = [], [], []
        for sr, alpha in zip(seed_roles, alphas, strict=True):
            playing = alpha[in_play]
            spreads.append(float(np.std(playing)) if playing.size else float("nan"))
            rank_correlations.append(_spearman(playing, sr["start_distance"][in_play]))
            movers, stayers = in_play & sr["mover"], in_play & ~sr["mover"]
            both = movers.any() and stayers.any()
            mover_gaps.append(
                float(alpha[movers].mean() - alpha[stayers].mean()) if both else float("nan")
            )
        rows.append(
            {
                "task": task,
                "roles": roles_name,
                "regime": regime,
                "seeds": [r["seed"] for r in group],
                "done_at_reset_per_pair": {
                    pair: [i for i, done in enumerate(role["done_at_reset"]) if done]
                    for pair, role in group[0]["roles"].items()
                },
                # done at reset (on every pair of the task): no claim about these robots
                "robots_excluded": [int(i) for i in np.flatnonzero(~in_play)],
                "robots_in_play": [int(i) for i in np.flatnonzero(in_play)],
                "alpha_spread": _over_seeds(spreads),
                "alpha_spread_per_seed": spreads,
                "rank_correlation_with_start_distance": _over_seeds(rank_correlations),
                "rank_correlation_per_seed": rank_correlations,
                "mover_minus_stayer_alpha": _over_seeds(mover_gaps),
                "cross_seed_agreement": cross_seed_agreement(alphas[:, in_play]),
            }
        )
        for robot in range(alphas.shape[1]):
            robots.append(
                {
                    "task": task,
                    "roles": roles_name,
                    "regime": regime,
                    "robot": robot,
                    "in_play": bool(in_play[robot]),
                    "start_distance": float(distance[robot]),
                    "moved_share": float(np.mean([sr["moved_share"][robot] for sr in seed_roles])),
                    "final_alpha": mean_and_ci(alphas[:, robot]),
                    "final_alpha_per_seed": alphas[:, robot].tolist(),
                }
            )
    tests = [(row, name) for row in rows for name in PERSONALISATION_TESTS]
    adjusted = holm([row[name]["p"] for row, name in tests])
    for (row, name), p_holm in zip(tests, adjusted, strict=True):
        row[name]["p_holm"] = float(p_holm)
    return {"claims": rows, "robots": robots}


def level_contrasts(runs: list[dict], which: str = "equal_total") -> list[dict]:
    """`CONTRASTS` per (task, roles) and metric, paired by seed: mean difference with t and
    bootstrap 95% intervals, paired t test (Holm over the table), d_z = mean / sd."""
    levels = {
        (*_group_key(r), r["regime"], r["seed"]): r["summary"][which]
        for r in runs
        if r["summary"][which] is not None
    }
    groups = sorted({key[:2] for key in levels})
    rows = []
    for task, roles_name in groups:
        for first, second in CONTRASTS:
            seeds = sorted(
                seed
                for (t, ro, regime, seed) in levels
                if (t, ro, regime) == (task, roles_name, first)
                and (task, roles_name, second, seed) in levels
            )
            if not seeds:
                continue
            for metric, _ in CONTRAST_METRICS:
                a = np.array([levels[(task, roles_name, first, s)][metric] for s in seeds])
                b = np.array([levels[(task, roles_name, second, s)][metric] for s in seeds])
                differences = a - b
                mean, half = mean_and_ci(differences)
                p = float("nan")
                sd = float(np.std(differences, ddof=1)) if len(seeds) > 1 else float("nan")
                if len(seeds) > 1 and sd > 0:
                    p = float(stats.ttest_rel(a, b).pvalue)
                rows.append(
                    {
                        "task": task,
                        "roles": roles_name,
                        "first": first,
                        "second": second,
                        "metric": metric,
                        "seeds": seeds,
                        "first_mean": float(a.mean()),
                        "second_mean": float(b.mean()),
                        "difference": mean,
                        "ci_half_width": half,
                        "bootstrap_ci": list(bootstrap_ci(differences)),
                        "d_z": mean / sd if sd and sd == sd else float("nan"),
                        "p": p,
                    }
                )
    for row, p_holm in zip(rows, holm([row["p"] for row in rows]), strict=True):
        row["p_holm"] = float(p_holm)
    return rows


# ---------------------------------------------------------------------------------------------
# Command
# ---------------------------------------------------------------------------------------------


def print_table(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    header = f"{'task':>15} {'roles':>14} {'regime':>24} {'n':>2} {'steps':>8}"
    header += "".join(f" {name:>15}" for _, name in TABLE_METRICS)
    print(header)
    for row in rows:
        line = (
            f"{row['task']:>15} {row['roles']:>14} {row['regime']:>24} {row['seeds']:>2} "
            f"{row['env_steps']:>8.0f}"
        )
        for metric, _ in TABLE_METRICS:
            mean, half = row[metric]
            line += f" {mean:>8.3f}±{_half_width(half):<6}"
        print(line)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--pairs",
        nargs="+",
        default=list(DEFAULT_TASKS),
        help="tasks: a library pair, pairs joined by '+', or " + ", ".join(MULTI_PAIR_TASKS),
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS))
    parser.add_argument(
        "--fixed-roles",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="train with reassign_slots=False: each robot keeps its first slot (default)",
    )
    parser.add_argument("--regimes", nargs="+", default=list(REGIMES), choices=REGIMES)
    parser.add_argument(
        "--no-obs", action="store_true", help="skip the alpha-in-observation (+obs) twins"
    )
    parser.add_argument(
        "--env-steps",
        type=int,
        default=DEFAULT_ENV_STEPS,
        help="world steps per run (a population's sum)",
    )
    parser.add_argument("--population-size", type=int, default=4)
    parser.add_argument("--perturbation-interval", type=int, default=2, help="iterations")
    parser.add_argument(
        "--ppo-settings",
        type=Path,
        default=PPO_SETTINGS_FILE,
        help="a comparison file whose config: block gives the PPO settings (default: the "
        "comparison's)",
    )
    parser.add_argument("--train-batch", type=int, help="world steps (default: the file's)")
    parser.add_argument("--minibatch", type=int, help="rows (default: the file's)")
    parser.add_argument("--epochs", type=int, help="(default: the file's)")
    parser.add_argument("--meta-lr", type=float, default=DEFAULT_META_LR)
    parser.add_argument("--max-steps", type=int, default=None, help="episode length override")
    parser.add_argument(
        "--num-worlds", type=int, help="worlds per EnvRunner (default: the family's)"
    )
    parser.add_argument(
        "--role-episodes",
        type=int,
        default=DEFAULT_ROLE_EPISODES,
        help="episodes per pair after training that read each robot's role",
    )
    parser.add_argument(
        "--out-dir", type=Path, default=Path(__file__).parent / "results" / "meta_alpha_roles"
    )
    return parser


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, every task checked before Ray starts (exit 2 naming the bad one)."""
    parser = _parser()
    args = parser.parse_args(argv)
    for task in args.pairs:
        try:
            pairs_of(task)
        except ValueError as error:
            parser.error(str(error))
    if args.role_episodes < 1:
        parser.error(f"--role-episodes must be >= 1, got {args.role_episodes}")
    try:
        ppo_settings(args)
    except ValueError as error:
        parser.error(str(error))
    return args


def _settings(args, argv) -> dict:
    return {
        "command": "python benchmarks/meta_alpha.py " + " ".join(argv or sys.argv[1:]),
        "env_steps_per_run": args.env_steps,
        "fixed_roles": args.fixed_roles,
        "population_size": args.population_size,
        "perturbation_interval": args.perturbation_interval,
        "ppo_settings_file": str(args.ppo_settings),
        "ppo": ppo_settings(args),
        "env_runners_of_a_single_run": env_runners_of(args.ppo_settings),
        "meta_lr": args.meta_lr,
        "initial_alpha": INITIAL_ALPHA,
        "num_worlds_per_env_runner": args.num_worlds,
        "max_steps": args.max_steps,
        "role_episodes": args.role_episodes,
        "final_iterations": FINAL_ITERATIONS,
        "ranking_metric": GLOBAL_RETURN_METRIC,
    }


def run_one(args, task: str, regime: str, seed: int, settings: dict, path: Path) -> None:
    """One (task, regime, seed) run, written to ``path`` at once (a rerun skips it)."""
    began = time.perf_counter()
    if regime.removesuffix(OBS_SUFFIX).startswith("population"):
        members, roles = run_members(args, task, regime, seed, args.out_dir / "tune")
    else:
        members, roles = run_single(args, task, regime, seed)
    run = {
        "task": task,
        "pairs": list(pairs_of(task)),
        "fixed_roles": args.fixed_roles,
        "regime": regime,
        "seed": seed,
        "env_steps": args.env_steps,
        "seconds": time.perf_counter() - began,
        "settings": settings,
        "members": members,
        "roles": roles,
    }
    run["summary"] = summarise_run(run, args.population_size)
    path.write_text(json.dumps(run, indent=1))
    print(f"{task} {regime} seed {seed}: {run['seconds']:.0f} s, wrote {path}")


def main(argv=None) -> dict:
    args = parse_args(argv)
    # One torch thread for what else runs here (the role episodes' policy); each learner
    # built here sets its own (`learner_threads`).
    torch.set_num_threads(1)
    runs_dir = args.out_dir / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    regimes = [r for r in regime_names(args.regimes) if not (args.no_obs and OBS_SUFFIX in r)]
    settings = _settings(args, argv)
    start = time.perf_counter()
    plan = [
        (seed, task, regime, run_path(runs_dir, task, args.fixed_roles, regime, seed))
        for seed in args.seeds  # seeds outermost: an interruption leaves whole seeds
        for task in args.pairs
        for regime in regimes
    ]
    try:
        to_run = [
            step for step in plan if not finished_run(step[3], args.env_steps, settings["ppo"])
        ]
    except ValueError as error:  # a run file of another budget: one line, before Ray starts
        sys.exit(f"meta_alpha.py: error: {error}")
    print(f"{len(plan)} runs, {len(plan) - len(to_run)} finished in an earlier run (skipped)")
    if to_run:
        start_local_ray(num_cpus=2)
        try:
            for seed, task, regime, path in to_run:
                run_one(args, task, regime, seed, settings, path)
                write_summary(args.out_dir, runs_dir)
        finally:
            ray.shutdown()
    result = write_summary(args.out_dir, runs_dir)
    result["seconds_this_invocation"] = time.perf_counter() - start
    print_table(
        result["equal_total"],
        "at equal total env steps (population: its best member; steps per member)",
    )
    print_table(result["equal_per_member"], "at equal steps per member (single runs at steps / P)")
    print(f"\nthis invocation: {result['seconds_this_invocation']:.0f} s")
    return result


def write_summary(out_dir: Path, runs_dir: Path) -> dict:
    """``meta_alpha.json``, ``meta_alpha.md`` and the alpha plot, from every run file so far."""
    runs = [normalised(json.loads(p.read_text())) for p in sorted(runs_dir.glob("*.json"))]
    for run in runs:  # from the curves, by this version's rules
        run["summary"] = summarise_run(run, run["settings"]["population_size"])
    with warnings.catch_warnings():  # scipy warns on the degenerate cases we report as NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        result = {
            "benchmark": "meta_alpha",
            "python": platform.python_version(),
            "runs": runs,
            "equal_total": table(runs, "equal_total"),
            "equal_per_member": table(runs, "equal_per_member"),
            "personalisation": personalisation(runs),
            "level_contrasts": level_contrasts(runs),
        }
    (out_dir / "meta_alpha.json").write_text(json.dumps(result, indent=1))
    (out_dir / "meta_alpha.md").write_text(markdown(runs, result))
    plot_alphas(runs, out_dir / "meta_alpha_alpha.png")
    return result


def _interval(stat: dict) -> str:
    if stat["mean"] != stat["mean"]:
        return "n/a"  # undefined on every seed (a shared alpha has no ranks)
    low, high = stat["bootstrap_ci"]
    boot = "n/a" if low != low else f"[{low:.3f}, {high:.3f}]"
    return f"{stat['mean']:.3f} ± {_half_width(stat['ci_half_width'])} (bootstrap {boot})"


def _p(value: float) -> str:
    return "n/a" if value != value else f"{value:.3f}"


def markdown(runs: list[dict], result: dict) -> str:
    """The tables as Markdown, with what the runs so far cover and what they took."""
    settings = runs[0]["settings"] if runs else {}
    seeds = sorted({r["seed"] for r in runs})
    lines = [
        "# AltruismPPO's alpha regimes (benchmarks/meta_alpha.py)",
        "",
        f"Command: `{settings.get('command', '')}`",
        "",
        f"Runs finished: {len(runs)} (seeds {seeds}), "
        f"{sum(r['seconds'] for r in runs) / 3600:.2f} h of wall-clock time in all. "
        "Means ± 95% confidence half-widths over seeds (n = seeds). Roles: `fixed_roles` "
        "trains with `reassign_slots=False` (each robot keeps its first slot), "
        "`reshared_roles` re-shares the free slots after every step.",
        "",
    ]
    for which, title in (
        ("equal_total", "At equal total env steps (population: its best member)"),
        ("equal_per_member", "At equal steps per member (single runs cut at steps / P)"),
    ):
        lines += [f"## {title}", ""]
        header = ["task", "roles", "regime", "n", "world steps"] + [n for _, n in TABLE_METRICS]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for row in result[which]:
            cells = [row["task"], row["roles"], row["regime"], str(row["seeds"])]
            cells += [f"{row['env_steps']:.0f}"]
            cells += [f"{row[m][0]:.3f} ± {_half_width(row[m][1])}" for m, _ in TABLE_METRICS]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")

    lines += [
        "## Level contrasts, paired by seed (at equal total env steps)",
        "",
        "Difference first - second: mean ± t 95% half-width, bootstrap 95% interval, d_z "
        "(mean / sd of the differences), paired t test p, Holm-corrected over this table.",
        "",
        "| task | roles | first - second | metric | n | first | second | difference | d_z "
        "| p | p (Holm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    metric_names = dict(CONTRAST_METRICS)
    for row in result["level_contrasts"]:
        low, high = row["bootstrap_ci"]
        boot = "" if low != low else f" [{low:.3f}, {high:.3f}]"
        lines.append(
            f"| {row['task']} | {row['roles']} | {row['first']} - {row['second']} | "
            f"{metric_names[row['metric']]} | {len(row['seeds'])} | {row['first_mean']:.3f} | "
            f"{row['second_mean']:.3f} | {row['difference']:+.3f} ± "
            f"{_half_width(row['ci_half_width'])}{boot} | "
            f"{'n/a' if row['d_z'] != row['d_z'] else format(row['d_z'], '.2f')} | "
            f"{_p(row['p'])} | {_p(row['p_holm'])} |"
        )
    lines.append("")

    claims = result["personalisation"]["claims"]
    lines += [
        "## Personalisation over the robots in play",
        "",
        "Robots done at reset (`env.done_mask` after `reset`) are excluded from every per-robot "
        "claim. Per seed: the spread (std) of the final alphas of the robots in play, their "
        "Spearman correlation with the start distance to the slot, and the mean alpha of the "
        "robots that moved in the role episodes minus that of the robots in play that never "
        "did; mean ± t 95% half-width (bootstrap interval) over seeds, one-sample t test p "
        "against 0. Cross-seed agreement: the mean Spearman correlation of the in-play "
        "robots' alphas between two seeds, p against relabelling the robots within each seed. "
        "p (Holm): over this table's p-values.",
        "",
        "| task | roles | regime | n | done at reset, per pair | excluded | alpha spread | "
        "rank corr. with start distance | p / Holm | mover - stayer alpha | p / Holm | "
        "cross-seed agreement | p / Holm |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in claims:
        done = "; ".join(
            f"{pair}: {robots}" for pair, robots in row["done_at_reset_per_pair"].items()
        )
        rank, gap = row["rank_correlation_with_start_distance"], row["mover_minus_stayer_alpha"]
        agreement = row["cross_seed_agreement"]
        mean_spearman = agreement["mean_spearman"]
        lines.append(
            f"| {row['task']} | {row['roles']} | {row['regime']} | {len(row['seeds'])} | "
            f"{done} | {row['robots_excluded']} | {_interval(row['alpha_spread'])} | "
            f"{_interval(rank)} | "
            f"{_p(rank['p'])} / {_p(rank['p_holm'])} | {_interval(gap)} | "
            f"{_p(gap['p'])} / {_p(gap['p_holm'])} | "
            f"{'n/a' if mean_spearman != mean_spearman else format(mean_spearman, '.3f')} | "
            f"{_p(agreement['p'])} / {_p(agreement['p_holm'])} |"
        )
    lines.append("")

    lines += [
        "## Per robot: role and final alpha",
        "",
        "Start distance to the slot (a multi-pair task: mean over its pairs), share of role "
        "episodes in which the robot moved (mean over seeds and pairs), final alpha mean ± t "
        "95% half-width over seeds. Robots not in play are done at reset: no claim.",
        "",
        "| task | roles | regime | robot | in play | start distance | moved share | final alpha |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for robot in result["personalisation"]["robots"]:
        mean, half = robot["final_alpha"]
        lines.append(
            f"| {robot['task']} | {robot['roles']} | {robot['regime']} | {robot['robot']} | "
            f"{'yes' if robot['in_play'] else 'no (done at reset)'} | "
            f"{robot['start_distance']:.2f} | {robot['moved_share']:.2f} | "
            f"{mean:.3f} ± {_half_width(half)} |"
        )
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
