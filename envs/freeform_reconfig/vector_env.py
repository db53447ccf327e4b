"""B worlds as one ``gymnasium.vector.VectorEnv`` with a slot per robot module: the training path.

All modules share one policy, so a module is one slot of a vector env, the convention of
SuperSuit's ``pettingzoo_env_to_vec_env_v1`` for parameter-shared training: slot ``b * N + i``
is module i of world b, and ``num_envs == B * N``. RLlib's ``SingleAgentEnvRunner`` samples
such an env at a fraction of the per-agent cost of its multi-agent runner.

=====================  ======================================================================
Import                 ``freeform_reconfig.vector_env(num_worlds=B, **env_kwargs)``
Arguments              ``num_worlds`` (1) and every argument of ``parallel_env`` except
                       ``render_mode``
Slots                  ``B * num_modules``; slot ``b * N + i`` is ``module_i`` of world b
Spaces                 ``single_observation_space`` / ``single_action_space``: the parallel
                       env's per-agent spaces; ``observation_space`` / ``action_space``
                       batched over the slots
Autoreset              ``AutoresetMode.NEXT_STEP`` per world: the step after a world's last
                       step resets it (its slots' actions are ignored, rewards are 0,
                       terminations and truncations False, observations the new start)
Seeding                ``reset(seed=s)`` seeds world b as ``parallel_env(...).reset(seed=s+b)``
=====================  ======================================================================

Everything else is the parallel env's (:mod:`freeform_reconfig.env`): observations, actions,
rewards, conflicts, termination, the episode metrics. The worlds are stepped together by
:class:`freeform_reconfig.batched.BatchedWorld`; world b follows exactly what
``parallel_env(**env_kwargs)`` does with the same seed and actions (the tests compare them).

Where the time goes (a profile of random actions on ``pair="random"``, N = 12, B = 32,
episodes of 200 steps, CPU time of one process per vector step on the project's shared 2-core
machine; no results file holds that profile, so only its order is given here: the speed
itself is ``benchmarks/env_throughput.py``'s, committed in
``benchmarks/results/env_throughput.json``). With the compiled kernels of
:mod:`freeform_reconfig.kernels` (``compiled=True``, the default; ``compiled=False`` is the
plain numpy path that the tests hold them to, bit for bit), largest first: the episode
metrics (the congruence search of the 32 worlds that end together, once per 200 steps, side
by side in ``metrics.congruence_many``; its slot look-ups, rasters, fit sums, minimax
reweighting and the pair hypotheses' third bound are compiled, its pair windows, rotations,
ICP bookkeeping and final polish are numpy, call by call and search by search), re-sharing
the free slots (the certificate is a kernel; the solver for the few worlds a step that it
cannot certify, each of which then changes its sharing), observations (two kernels, numpy's
sort for the rows whose equal distances show and numpy's ``tanh``; the rest is the arrays
handed to them), the world's step (the arcs' trigonometry in numpy a good part of it), resets
(the target placement ``env._place_target`` most of it: random shapes are grown by a kernel,
and a named pair's placement is computed once); then, each small, slot geometry, mean
fields, infos and their neighbour lists, settling, checking shapes formed off their slots,
rewards, actions and turn-taking. So no one part is most of the time any more: what is left
is numpy's cost per call in the congruence search's per-search work, the solver's loop, the
target placement and the world's arcs.

Infos (a gymnasium vector info dict: arrays with a leading slot axis, with ``_key`` masks):
``mean_field_reward``, ``global_reward`` (floats), ``module_index`` (int: i of slot b*N+i),
``done`` (bool), ``conflicts`` (int, (slots, 3), kinds in ``CONFLICT_KINDS`` order) on every
step, and on a world's last step ``episode_metrics`` (a dict of float arrays, masked to the
slots of the worlds that ended). Bad actions (NaN, inf, wrong shape) raise a ``ValueError``
naming the slot, its world and module, and leave every world unchanged.

Two infos serve learners that read the neighbours' observations and actions (MFPPO's
critic), which on a vector path live in the other slots of the same world; both come with
every observation, the reset's included:

* ``neighbours`` (int, (slots, K)): the world-local module ids of the slot's neighbours in the
  state of the observation it comes with (bonded, or within ``neighbour_radius``: the
  parallel env's ``infos[agent]["neighbours"]``), ascending, padded with -1. K is the largest
  neighbour count of that step, so the array stays small (a module touches at most a handful
  of others) and no neighbour is ever cut off; K varies from step to step. The parallel env
  reports a step's neighbours with the step's infos but none at reset; here the reset's
  infos have them too, so the first observation has its neighbours as well.
* ``world_episode_id`` (int): the same in all slots of a world for one of its episodes, new at
  each of its resets, drawn from the OS's entropy (not from the seeded generators, so seeding
  still reproduces every world exactly): together with the slot's ``module_index`` it tells
  a learner which slot episodes are the modules of one world episode.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from scipy.optimize import linear_sum_assignment

from . import infos as keys
from . import kernels, library
from .batched import BatchedWorld
from .configuration import Configuration, bonds_of
from .env import (
    ACTION_SIZE,
    CONFLICT_KINDS,
    EPISODE_CONGRUENCE_REFINEMENTS,
    SHAPE_CHECK_TOLERANCES,
    SHARING_CERTIFICATE_MAX_MODULES,
    SHARING_MARGIN,
    SHARING_ROUNDS,
    FreeformReconfigEnv,
    _place_target,
    _require_int,
    advance_turn_taking,
    episode_metrics,
    new_turn_taking,
    real_array,
    shape_formed,
    sharing_is_optimal,
)
from .metrics import congruence_many
from .observations import TurnTaking, observe, out_of_frames, schedule_numbers, slot_frames
from .rewards import mean_field_rewards, module_rewards, target_bond_share

# More worlds than this in one process buy no speed (the arrays outgrow the caches) and
# usually mean a typo: refuse them with a message rather than exhaust memory.
MAX_WORLDS = 4096
# World episode ids are drawn below 2**62: a collision among a run's episodes is negligible
# and the ids stay int64.
WORLD_EPISODE_ID_BOUND = 2**62


class FreeformReconfigVectorEnv(VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_worlds: int = 1, compiled: bool = True, **env_kwargs):
        """``compiled``: the hot paths by the kernels of :mod:`freeform_reconfig.kernels`
        (the default), else by the plain numpy code that the tests hold them to."""
        _require_int("num_worlds", num_worlds, minimum=1)
        if num_worlds > MAX_WORLDS:
            raise ValueError(f"num_worlds must be at most {MAX_WORLDS}, got {num_worlds}")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("render_mode: the vector env does not render; use parallel_env")
        # the reference env checks every argument and holds the pairs, spaces and settings
        self.reference = FreeformReconfigEnv(**env_kwargs)
        self.num_worlds, self.num_modules = int(num_worlds), self.reference.num_modules
        self.num_envs = self.num_worlds * self.num_modules
        agent = self.reference.possible_agents[0]
        self.single_observation_space = self.reference.observation_space(agent)
        self.single_action_space = self.reference.action_space(agent)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self.compiled = bool(compiled)
        self.world = BatchedWorld(self.num_worlds, self.num_modules, compiled=self.compiled)
        self._generators = [np.random.default_rng() for _ in range(self.num_worlds)]
        # world episode ids: unseeded on purpose (see the module docstring)
        self._episode_id_generator = np.random.default_rng()
        self._world_episode_ids = np.zeros(self.num_worlds, dtype=np.int64)
        self._module_index = np.tile(np.arange(self.num_modules), self.num_worlds)
        self._ended = np.zeros(self.num_worlds, dtype=bool)
        shape = (self.num_worlds, self.num_modules)
        self._target_slots = np.zeros((*shape, 2))
        self._module_slots = np.zeros((*shape, 2))
        self._assignment = np.zeros(shape, dtype=np.int64)
        self._slot_adjacency = np.zeros((*shape, self.num_modules), dtype=bool)
        self._done = np.zeros(shape, dtype=bool)
        self._moved = np.zeros(shape, dtype=bool)
        self._turns = TurnTaking(
            requested=np.zeros(shape, dtype=bool),
            waited=np.zeros(shape, dtype=np.int64),
            priority=np.zeros(shape, dtype=np.float32),
        )
        self._conflict_counts = np.zeros((*shape, len(CONFLICT_KINDS)), dtype=np.int64)
        self._attempts = np.zeros(shape, dtype=np.int64)
        self._open_steps = np.zeros(shape, dtype=np.int64)
        self._last_roll_step = np.zeros(self.num_worlds, dtype=np.int64)
        self._shape_checked_at = np.full((*shape, 2), np.nan)
        self._travelled = np.zeros(shape)
        self._steps = np.zeros(self.num_worlds, dtype=np.int64)
        self._pair_names = [""] * self.num_worlds
        self._placements: dict = {}  # per named pair: see _library_placement
        self._has_reset = False

    # --- reset -----------------------------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            seeds = [seed + b for b in range(self.num_worlds)] if np.isscalar(seed) else seed
            if len(seeds) != self.num_worlds:
                raise ValueError(
                    f"reset(seed=...): a list of seeds needs one per world ({self.num_worlds}), "
                    f"got {len(seeds)}"
                )
            self._generators = [np.random.default_rng(s) for s in seeds]
        self._reset_worlds(np.ones(self.num_worlds, dtype=bool))
        self._has_reset = True
        return self._observations(), self._infos(np.zeros(self.num_worlds, dtype=bool))

    def _reset_worlds(self, worlds: np.ndarray) -> None:
        """Start each world in the mask on a new pair, as ``FreeformReconfigEnv.reset`` does."""
        reference = self.reference
        for b in np.flatnonzero(worlds):
            rng = self._generators[b]
            name = reference._pair_names[rng.integers(len(reference._pair_names))]
            if name == library.RANDOM_PAIR:
                start, target = library.random_pair(self.num_modules, rng)
                placement = _place_target(start, target), target.adjacency()
            else:
                start, target = reference._pairs[name]
                placement = self._library_placement(name, start, target)
            self._pair_names[b] = name
            (self._target_slots[b], self._assignment[b]), self._slot_adjacency[b] = placement
            # drawn where FreeformReconfigEnv.reset draws it: after the pair
            fresh = new_turn_taking(self.num_modules, reference.turn_taking_observations, rng)
            self._turns.priority[b] = fresh.priority
            assignment = self._assignment[b]
            self.world.set_world(
                b, start.positions, self._slot_adjacency[b][np.ix_(assignment, assignment)]
            )
        self._world_episode_ids[worlds] = self._episode_id_generator.integers(
            1, WORLD_EPISODE_ID_BOUND, size=int(worlds.sum())
        )
        self._steps[worlds] = 0
        self._moved[worlds] = False
        self._turns.requested[worlds] = False
        self._turns.waited[worlds] = 0
        self._done[worlds] = False
        self._conflict_counts[worlds] = 0
        self._attempts[worlds] = 0
        self._open_steps[worlds] = 0
        self._last_roll_step[worlds] = 0
        self._shape_checked_at[worlds] = np.nan  # never checked
        self._travelled[worlds] = 0.0
        self._ended[worlds] = False
        self._reassigned()
        self._refresh_geometry()
        self._settle_arrivals(worlds)
        self._update_assignment(worlds)
        self._settle_arrivals(worlds)

    def _library_placement(self, name: str, start: Configuration, target: Configuration):
        """``_place_target(start, target)`` and the target's bonds for a named pair, computed at
        its first episode and kept: a named pair always starts from the same configuration,
        and the placement depends on nothing else (the arrays are copied out, never changed)."""
        placement = self._placements.get(name)
        if placement is None:
            placement = self._placements[name] = _place_target(start, target), target.adjacency()
        return placement

    # --- step: validate actions -> move -> bonds and conflicts -> rewards -> obs and infos ---

    def step(self, actions):
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        commands = self._validated_actions(actions)
        if self.reference.observation_frame == "slot":  # velocities given in the slot frame
            commands[..., :2] = out_of_frames(commands[..., :2], *slot_frames(self._slot_offsets))
        resetting = self._ended.copy()  # next-step autoreset: these worlds start anew now
        active = ~resetting
        open_at_start = ~self._done & active[:, None]
        wants_to_move = (commands[..., 2] > 0) & open_at_start

        before_distance, before_share = self._slot_distance, self._bond_share
        # copies: the batched world updates its arrays in place
        positions_before = self.world.positions.copy()
        bonded_before = self.world.adjacency.copy()
        outcome = self.world.step(commands[..., :2], wants_to_move)
        self._steps[active] += 1
        self._moved = outcome.moving
        advance_turn_taking(self._turns, wants_to_move, outcome.moving)
        self._refresh_geometry()
        self._settle_arrivals(active)

        conflicts = np.stack([outcome.collisions, outcome.loops, outcome.breaks], axis=-1)
        self._conflict_counts += conflicts
        self._attempts += wants_to_move
        self._open_steps += open_at_start
        rolled = outcome.moving.any(axis=-1)
        self._last_roll_step[rolled] = self._steps[rolled]
        travel = self.world.positions - positions_before  # np.linalg.norm's sum and root:
        self._travelled += np.sqrt(
            travel[..., 0] * travel[..., 0] + travel[..., 1] * travel[..., 1]
        )
        reference = self.reference
        rewards = module_rewards(
            reference.coefficients,
            slot_distance_before=before_distance,
            slot_distance_after=self._slot_distance,
            bond_share_before=before_share,
            bond_share_after=self._bond_share,
            conflicts=conflicts,
        )
        # the step's neighbourhood, as FreeformReconfigEnv.step's
        step_neighbours = self._neighbours() | bonded_before | outcome.contacts
        mean_field = mean_field_rewards(rewards, step_neighbours)
        # rewards.mean(axis=-1): the same sum and division, without its wrapper
        global_reward = np.repeat(
            np.add.reduce(rewards, axis=-1, keepdims=True) / self.num_modules,
            self.num_modules,
            axis=-1,
        )

        self._update_assignment(rolled)
        if reference.termination == "distributed":
            finished = self._done.all(axis=-1)
            finished |= self._shapes_formed_off_slots(active & ~finished)
        else:
            on_slot = self._slot_distance <= reference.slot_tolerance
            finished = on_slot.mean(axis=-1) >= reference.congruence_threshold
        finished &= active
        truncated = active & ~finished & (self._steps >= reference.max_steps)
        ending = finished | truncated
        metrics = self._episode_metrics(ending, finished)

        if resetting.any():
            self._reset_worlds(resetting)
            rewards[resetting] = mean_field[resetting] = 0.0
            global_reward = np.where(resetting[:, None], 0.0, global_reward)
            conflicts[resetting] = 0
        self._ended = ending
        infos = self._infos(ending, metrics)
        infos[keys.MEAN_FIELD_REWARD] = mean_field.reshape(-1)
        infos[keys.GLOBAL_REWARD] = global_reward.reshape(-1)
        infos[keys.CONFLICTS] = conflicts.reshape(-1, len(CONFLICT_KINDS))
        slots = np.ones(self.num_envs, dtype=bool)
        for key in (keys.MEAN_FIELD_REWARD, keys.GLOBAL_REWARD, keys.CONFLICTS):
            infos[f"_{key}"] = slots
        return (
            self._observations(),
            rewards.reshape(-1),
            np.repeat(finished, self.num_modules),
            np.repeat(truncated, self.num_modules),
            infos,
        )

    def _validated_actions(self, actions) -> np.ndarray:
        """(B, N, 3) clipped actions with the velocity's norm capped at 1, as the parallel env."""
        commands = real_array(actions)  # a float64 copy: clipped in place below
        if commands is None:
            raise ValueError(
                f"actions must be a numeric array of shape ({self.num_envs}, {ACTION_SIZE}), "
                f"got {type(actions).__name__} {_short_repr(actions)}"
            )
        if commands.shape != (self.num_envs, ACTION_SIZE):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {ACTION_SIZE}) (slots x action), "
                f"got {commands.shape}"
            )
        if self.compiled:  # the check, the clip and the cap in one pass (the same values)
            slot = kernels.clip_actions(commands)
        else:
            finite = np.isfinite(commands).all(axis=1)
            slot = -1 if finite.all() else int(np.flatnonzero(~finite)[0])
        if slot >= 0:
            world, module = divmod(slot, self.num_modules)
            raise ValueError(
                f"action of slot {slot} (world {world}, module_{module}) is not finite: "
                f"{commands[slot].tolist()}"
            )
        if not self.compiled:
            np.clip(commands, -1.0, 1.0, out=commands)
            velocities = commands[:, :2]
            # np.linalg.norm(velocities, axis=1, keepdims=True): the same sum and root,
            # without its wrapper
            x, y = velocities[:, 0], velocities[:, 1]
            norms = np.sqrt(x * x + y * y)[:, None]
            np.divide(velocities, np.maximum(norms, 1.0), out=velocities)
        return commands.reshape(self.num_worlds, self.num_modules, ACTION_SIZE)

    # --- derived state (FreeformReconfigEnv's, with a world axis) ---------------------------

    def _slots_of_modules(self) -> np.ndarray:
        """(B, N, 2): each module's slot; kept by ``_reassigned`` as the assignment changes."""
        return self._module_slots

    def _reassigned(self, worlds: np.ndarray | None = None) -> None:
        """Recompute the modules' slots after a change of ``_target_slots`` or ``_assignment``
        (in the worlds of the mask ``worlds``; all by default)."""
        if worlds is None:
            self._module_slots = np.take_along_axis(
                self._target_slots, self._assignment[..., None], axis=1
            )
            return
        (index,) = np.nonzero(worlds)
        self._module_slots[index] = self._target_slots[index[:, None], self._assignment[index]]

    def _refresh_geometry(self) -> None:
        if self.compiled:
            shape = self._module_slots.shape[:-1]
            self._slot_offsets, self._slot_distance = np.empty((*shape, 2)), np.empty(shape)
            self._bond_share = np.empty(shape)
            kernels.slot_geometry(
                self.world.positions,
                self._module_slots,
                self.world.adjacency,
                self.world.target_adjacency,
                self._slot_offsets,
                self._slot_distance,
                self._bond_share,
            )
            return
        self._slot_offsets = offsets = self._module_slots - self.world.positions
        # np.linalg.norm(offsets, axis=-1): the same sum and root, without its wrapper
        self._slot_distance = np.sqrt(
            offsets[..., 0] * offsets[..., 0] + offsets[..., 1] * offsets[..., 1]
        )
        self._bond_share = target_bond_share(self.world.adjacency, self.world.target_adjacency)

    def _module_target_adjacency(self, worlds: np.ndarray) -> np.ndarray:
        assignment = self._assignment[worlds]
        index = np.arange(len(assignment))[:, None, None]
        return self._slot_adjacency[worlds][index, assignment[:, :, None], assignment[:, None, :]]

    def _settle_arrivals(self, worlds: np.ndarray) -> None:
        """As ``FreeformReconfigEnv._settle_arrivals``, in the worlds of the mask."""
        arrivals = (
            worlds[:, None] & ~self._done & (self._slot_distance <= self.reference.slot_tolerance)
        )
        if arrivals.any():
            self._done |= self.world.settle(arrivals, self._slots_of_modules())
            self._refresh_geometry()

    def _update_assignment(self, worlds: np.ndarray) -> None:
        """As ``FreeformReconfigEnv._update_assignment``, in the worlds of the mask."""
        if not self.reference.reassign_slots:
            return
        free = ~self._done
        held = self._slots_of_modules()
        # as reassign_free_slots: the solver runs only where the certificate fails, and the
        # sharing changes only where it found another optimum
        if self.compiled:
            distances = np.empty((self.num_worlds, self.num_modules, self.num_modules))
            worlds = np.ascontiguousarray(worlds, dtype=bool)
            kernels.slot_costs(self.world.positions, np.ascontiguousarray(held), worlds, distances)
            unsettled = kernels.uncertified_sharings(
                distances,
                free,
                worlds,
                SHARING_MARGIN,
                SHARING_ROUNDS,
                SHARING_CERTIFICATE_MAX_MODULES,
            )
        else:
            gaps = self.world.positions[:, :, None, :] - held[:, None, :, :]
            distances = np.sqrt(np.einsum("bijk,bijk->bij", gaps, gaps))
            unsettled = worlds & free.any(axis=-1)
            unsettled &= ~sharing_is_optimal(distances, free & unsettled[:, None])
        solve = np.flatnonzero(unsettled)
        if not len(solve):
            return
        changed = np.zeros(self.num_worlds, dtype=bool)
        modules = np.arange(self.num_modules)
        for b in solve:
            free_modules = modules[free[b]]
            # with every module free the costs are the whole matrix (no copy)
            costs = distances[b]
            if len(free_modules) < self.num_modules:
                costs = costs[free_modules[:, None], free_modules]
            _, columns = linear_sum_assignment(costs)
            if np.any(columns != modules[: len(columns)]):
                held_slots = self._assignment[b, free_modules]
                self._assignment[b, free_modules] = held_slots[columns]
                changed[b] = True
        if changed.any():
            self.world.target_adjacency[changed] = self._module_target_adjacency(changed)
            self._reassigned(changed)
            self._refresh_geometry()

    def _shapes_formed_off_slots(self, worlds: np.ndarray) -> np.ndarray:
        """(B,) As ``FreeformReconfigEnv._shape_formed_off_slots``, in the worlds of the mask."""
        limit = SHAPE_CHECK_TOLERANCES * self.reference.slot_tolerance
        near = worlds & (self._slot_distance <= limit).all(axis=-1)
        formed = np.zeros(self.num_worlds, dtype=bool)
        if not near.any():  # the common case: no world needs its positions compared
            return formed
        changed = np.any(self.world.positions != self._shape_checked_at, axis=(-2, -1))
        for b in np.flatnonzero(near & changed):
            self._shape_checked_at[b] = self.world.positions[b]
            formed[b] = shape_formed(self.configuration(b), self.target_configuration(b))
        return formed

    def _episode_metrics(self, worlds: np.ndarray, succeeded: np.ndarray):
        """Per slot, the metrics of the episodes that ended (NaN elsewhere), or None."""
        if not worlds.any():
            return None
        metrics: dict[str, np.ndarray] = {}
        slots = self._slots_of_modules()
        ending = np.flatnonzero(worlds)
        pairs = [
            (
                Configuration(self.world.positions[b].copy(), bonds_of(self.world.adjacency[b])),
                Configuration(slots[b].copy(), bonds_of(self.world.target_adjacency[b])),
            )
            for b in ending
        ]
        # the worlds that end together are scored side by side (the same results as one by one)
        results = congruence_many(
            pairs, max_refinements=EPISODE_CONGRUENCE_REFINEMENTS, compiled=self.compiled
        )
        for b, (configuration, target), result in zip(ending, pairs, results, strict=True):
            values = episode_metrics(
                configuration,
                target,
                self._conflict_counts[b],
                int(self._steps[b]),
                attempts=self._attempts[b],
                open_steps=self._open_steps[b],
                travelled=self._travelled[b],
                success=bool(succeeded[b]),
                last_roll_step=int(self._last_roll_step[b]),
                congruence_result=result,
            )
            for key, value in values.items():
                column = metrics.setdefault(key, np.full(self.num_worlds, np.nan))
                column[b] = value
        return {key: np.repeat(column, self.num_modules) for key, column in metrics.items()}

    def _observations(self) -> np.ndarray:
        world, reference = self.world, self.reference
        observations = observe(
            offsets=world.offsets,
            distances=world.distances,
            adjacency=world.adjacency,
            slot_offsets=self._slot_offsets,
            done=self._done,
            moved=self._moved,
            target_bond_share=self._bond_share,
            sensing_radius=reference.sensing_radius,
            max_neighbours=reference.max_neighbours,
            turn_taking=self._turns if reference.turn_taking_observations else None,
            frame=reference.observation_frame,
            compiled=self.compiled,
        )
        if reference.schedule_observation:
            schedule = schedule_numbers(self._turns.priority, self._steps)
            observations = np.concatenate([observations, schedule[..., None]], axis=-1)
        return observations.reshape(self.num_envs, -1)

    def _neighbours(self) -> np.ndarray:
        """(B, N, N): bonded or within ``neighbour_radius``, as ``FreeformReconfigEnv``'s."""
        world = self.world
        return world.adjacency | (world.distances <= self.reference.neighbour_radius)

    def _neighbour_ids(self) -> np.ndarray:
        """(slots, K): :func:`padded_neighbour_ids` of :meth:`_neighbours`."""
        if not self.compiled:
            return padded_neighbour_ids(self._neighbours().reshape(self.num_envs, -1))
        world = self.world
        ids = np.empty((self.num_envs, self.num_modules), dtype=np.int64)
        widest = kernels.neighbour_ids(
            world.adjacency, world.distances, float(self.reference.neighbour_radius), ids
        )
        return np.ascontiguousarray(ids[:, :widest])

    def _infos(self, ending: np.ndarray, metrics: dict | None = None) -> dict:
        slots = np.ones(self.num_envs, dtype=bool)
        infos = {
            keys.MODULE_INDEX: self._module_index,
            f"_{keys.MODULE_INDEX}": slots,
            keys.DONE: self._done.reshape(-1).copy(),
            f"_{keys.DONE}": slots,
            keys.NEIGHBOURS: self._neighbour_ids(),
            f"_{keys.NEIGHBOURS}": slots,
            keys.WORLD_EPISODE_ID: np.repeat(self._world_episode_ids, self.num_modules),
            f"_{keys.WORLD_EPISODE_ID}": slots,
        }
        if metrics is not None:
            mask = np.repeat(ending, self.num_modules)
            infos[keys.EPISODE_METRICS] = {
                **metrics,
                **{f"_{key}": mask for key in metrics},
            }
            infos[f"_{keys.EPISODE_METRICS}"] = mask
        return infos

    # --- public state, per world -------------------------------------------------------------

    def configuration(self, world: int) -> Configuration:
        """World ``world``'s positions and bonds (as ``FreeformReconfigEnv.configuration``)."""
        return Configuration(
            self.world.positions[world].copy(), bonds_of(self.world.adjacency[world])
        )

    def target_configuration(self, world: int) -> Configuration:
        """World ``world``'s target slots, row i module i's, and target bonds."""
        return Configuration(
            self._slots_of_modules()[world].copy(), bonds_of(self.world.target_adjacency[world])
        )

    @property
    def done_mask(self) -> np.ndarray:
        """(B, N): on its slot and holding still."""
        return self._done

    def pair_name(self, world: int) -> str:
        return self._pair_names[world]

    def close(self, **kwargs):
        pass


def padded_neighbour_ids(neighbours: np.ndarray) -> np.ndarray:
    """(slots, N) bool -> (slots, K) int64: each row's True columns ascending, -1 padded.

    K is the largest row count (0 when no slot has a neighbour).
    """
    rows, columns = np.nonzero(neighbours)
    counts = np.bincount(rows, minlength=len(neighbours))
    ids = np.full((len(neighbours), int(counts.max(initial=0))), -1, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ids[rows, np.arange(len(rows)) - starts[rows]] = columns
    return ids


def _short_repr(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def vector_env(
    num_worlds: int = 1, compiled: bool = True, **env_kwargs
) -> FreeformReconfigVectorEnv:
    """B worlds, a slot per module; other arguments as :func:`freeform_reconfig.parallel_env`
    (``compiled=False``: the plain numpy path, the compiled kernels' reference)."""
    return FreeformReconfigVectorEnv(num_worlds=num_worlds, compiled=compiled, **env_kwargs)
