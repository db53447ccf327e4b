"""The simulator for RLlib, registered as ``"FreeformReconfig-v1"``: two faces of one env.

* Multi-agent: `make_env(env_config)` returns `FreeformReconfigMultiAgentEnv`, an RLlib
  ``MultiAgentEnv`` (one agent per robot). RLlib's own ``ParallelPettingZooEnv`` keeps a stale
  ``agents`` list and renders with a mode argument PettingZoo no longer takes, so this thin
  adapter forwards the parallel env directly.
* Vector: when RLlib's `SingleAgentEnvRunner` (``gym_env_vectorize_mode="vector_entry_point"``)
  asks the same creator for ``num_envs`` slots, `make_env` returns
  :func:`freeform_reconfig.vector_env` with ``num_envs / num_modules`` worlds (slot
  ``b * N + i`` is robot i of world b). `SlotEnvRunner` is that runner with
  ``num_envs_per_env_runner`` counting worlds, as it does on the multi-agent path.

``env_config`` holds the keyword arguments of :func:`freeform_reconfig.parallel_env`.

Both faces report each robot's ``neighbours`` with every observation, the first included:
the parallel env's reset infos are empty, so the adapter adds them there (the ids the
parallel env's next step would report for the start state). A learner that reads the
neighbours of observation t (MFPPO's critic) then finds them for t = 0 too, on both paths.
"""

from __future__ import annotations

import contextlib
import functools

import gymnasium as gym
import numpy as np
from gymnasium.wrappers.vector import DictInfoToList
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env import single_agent_env_runner as rllib_single_agent_env_runner
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.spaces.space_utils import unbatch as rllib_unbatch

import freeform_reconfig
from rllib_altruism.connectors.columns import INFO_NEIGHBOURS
from rllib_altruism.garbage_collection import fewer_collections

ENV_NAME = freeform_reconfig.ENV_NAME


class FreeformReconfigMultiAgentEnv(MultiAgentEnv):
    def __init__(self, config: dict | None = None):
        super().__init__()
        self.par_env = freeform_reconfig.parallel_env(**dict(config or {}))
        self.possible_agents = list(self.par_env.possible_agents)
        self.agents = []
        self.observation_spaces = {
            a: self.par_env.observation_space(a) for a in self.possible_agents
        }
        self.action_spaces = {a: self.par_env.action_space(a) for a in self.possible_agents}
        self.observation_space = gym.spaces.Dict(self.observation_spaces)
        self.action_space = gym.spaces.Dict(self.action_spaces)
        self.render_mode = self.par_env.render_mode

    def reset(self, *, seed=None, options=None):
        observations, infos = self.par_env.reset(seed=seed, options=options)
        self.agents = list(self.par_env.agents)
        for agent, neighbours in zip(
            self.par_env.possible_agents, neighbour_ids(self.par_env), strict=True
        ):
            infos.setdefault(agent, {})[INFO_NEIGHBOURS] = neighbours
        return observations, infos

    def step(self, action_dict):
        observations, rewards, terminateds, truncateds, infos = self.par_env.step(action_dict)
        self.agents = list(self.par_env.agents)
        # all robots stay until the episode ends, so "__all__" is any agent's flag
        terminateds["__all__"] = all(terminateds.values())
        truncateds["__all__"] = all(truncateds.values()) and not terminateds["__all__"]
        return observations, rewards, terminateds, truncateds, infos

    def render(self):
        return self.par_env.render()

    def close(self):
        self.par_env.close()


def neighbour_ids(par_env) -> list[tuple[int, ...]]:
    """Per robot, its neighbours' ids now, as the parallel env's step infos give them."""
    world = par_env.world
    neighbours = world.adjacency | (world.distances <= par_env.neighbour_radius)
    return [tuple(np.flatnonzero(row).tolist()) for row in neighbours]


# The key RLlib's SingleAgentEnvRunner adds to env_config for a vector entry point.
NUM_ENVS_KEY = "num_envs"


def num_robots_of(env_config) -> int:
    """N, the robots per world, as the env builds it from `env_config`."""
    return freeform_reconfig.parallel_env(**_env_kwargs(env_config)).num_modules


def make_env(config) -> FreeformReconfigMultiAgentEnv | gym.vector.VectorEnv:
    """The env creator registered as ``"FreeformReconfig-v1"``.

    Returns the ``MultiAgentEnv``; or, when `config` holds ``num_envs`` (RLlib's vector entry
    point), the vector env with that many slots, ``num_envs / num_modules`` worlds.
    """
    config = dict(config or {})
    if NUM_ENVS_KEY not in config:
        return FreeformReconfigMultiAgentEnv(config)
    num_slots = config.pop(NUM_ENVS_KEY)
    num_robots = num_robots_of(config)
    if not isinstance(num_slots, int) or num_slots < 1 or num_slots % num_robots:
        raise ValueError(
            f"num_envs {num_slots!r}: the vector env has one slot per robot, so the number of "
            f"slots must be a positive multiple of num_modules ({num_robots})"
        )
    return freeform_reconfig.vector_env(num_worlds=num_slots // num_robots, **config)


def _env_kwargs(env_config) -> dict:
    kwargs = dict(env_config or {})
    kwargs.pop(NUM_ENVS_KEY, None)
    return kwargs


class SlotEnvRunner(SingleAgentEnvRunner):
    """RLlib's `SingleAgentEnvRunner` over the vector env, ``num_envs_per_env_runner`` worlds.

    RLlib's runner asks the env creator for ``num_envs_per_env_runner`` sub-envs and checks
    the env has that many; for this env a sub-env is a slot (one robot), so this runner asks
    for ``worlds * N`` slots and otherwise runs RLlib's code unchanged: one sample call steps
    ``rollout_fragment_length`` world steps in each of its slots. The setting keeps the
    meaning it has on the multi-agent path, worlds per EnvRunner.

    The slots' infos reach the episodes as Python values (`SlotInfoList`, in place of
    gymnasium's `DictInfoToList`, whose per-slot numpy scalars made the episodes several
    times slower to pickle on their way to the learner). While it samples, RLlib's loop
    splits the observations and actions into rows with `unbatch_rows` (see there).
    """

    @override(SingleAgentEnvRunner)
    def make_env(self) -> None:
        # self.config is this runner's own unfrozen copy
        worlds = self.config.num_envs_per_env_runner
        self.config.num_envs_per_env_runner = worlds * num_robots_of(self.config.env_config)
        try:
            super().make_env()
        finally:
            self.config.num_envs_per_env_runner = worlds
        if isinstance(self.env, DictInfoToList):
            self.env = SlotInfoList(self.env.env)

    @override(SingleAgentEnvRunner)
    def sample(self, *args, **kwargs):
        # every slot's info dict and episode item per step: fewer collector passes over
        # them (`rllib_altruism.garbage_collection`)
        with fewer_collections(), rows_unbatched_at_once():
            return super().sample(*args, **kwargs)

    @override(SingleAgentEnvRunner)
    def _make_on_episode_callback(self, which: str, idx: int, episodes) -> None:
        # RLlib makes the on_episode_step call for every slot at every step (every robot of
        # every world): with no callback defining it, 48k calls of a no-op per 4000 world
        # steps, a visible share of a sample() call in a profile. Skipped then; every other
        # callback as RLlib makes it.
        if which == "on_episode_step" and not self._on_episode_step_defined:
            return
        super()._make_on_episode_callback(which, idx, episodes)

    @functools.cached_property
    def _on_episode_step_defined(self) -> bool:
        """Whether a configured callback (object or function) defines on_episode_step."""
        return bool(self.config.callbacks_on_episode_step) or any(
            type(callback).on_episode_step is not RLlibCallback.on_episode_step
            for callback in self._callbacks
        )


def unbatch_rows(batch):
    """RLlib's `unbatch` with its common case taken at once.

    RLlib's `SingleAgentEnvRunner` splits every step's observations and actions into one
    item per slot with `unbatch`, which rebuilds each item through dm-tree (two tree calls
    per slot: an eighth of a 240-slot ``sample()`` call). For a plain array, the vector env's
    observations and the actions, each item is the array's row, so its rows are returned as
    they are (``list(array)``: the same views RLlib's ``array[i]`` gives); anything nested
    goes to RLlib's `unbatch` (tested against it).
    """
    if type(batch) is np.ndarray and batch.ndim > 0:
        return list(batch)
    return rllib_unbatch(batch)


@contextlib.contextmanager
def rows_unbatched_at_once():
    """RLlib's env-runner module calls `unbatch_rows` for `unbatch` inside the block.

    The env runner module looks its ``unbatch`` up when a step runs (Ray 2.60; checked by
    ``tests/rllib_altruism/test_ray_seams.py``), so this swaps it for the block only.
    """
    original = rllib_single_agent_env_runner.unbatch
    rllib_single_agent_env_runner.unbatch = unbatch_rows
    try:
        yield
    finally:
        rllib_single_agent_env_runner.unbatch = original


class SlotInfoList(gym.vector.VectorWrapper):
    """A vector env's infos (dict of slot arrays, ``_key`` masks) as one dict per slot.

    What gymnasium's `DictInfoToList` does (the form RLlib's SingleAgentEnvRunner expects),
    with Python values (``array.tolist()``) instead of numpy scalars.
    """

    def reset(self, **kwargs):
        observations, infos = self.env.reset(**kwargs)
        return observations, slot_infos(infos, self.num_envs)

    def step(self, actions):
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        return observations, rewards, terminations, truncations, slot_infos(infos, self.num_envs)


def slot_infos(infos: dict, num_slots: int) -> list[dict]:
    """Per slot, the entries of `infos` its ``_key`` mask gives it (all slots without one)."""
    per_slot = [{} for _ in range(num_slots)]
    for key, values in infos.items():
        if key.startswith("_"):
            continue
        mask = infos.get(f"_{key}")
        slots = range(num_slots) if mask is None or mask.all() else np.flatnonzero(mask)
        if isinstance(values, dict):
            values = slot_infos(values, num_slots)
        else:
            values = np.asarray(values).tolist()
        for slot in slots:
            per_slot[slot][key] = values[slot]
    return per_slot
