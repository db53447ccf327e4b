"""Freeform Reconfig: N freeform modules in 2D reconfigure from a start into a target shape.

=====================  ======================================================================
Import                 ``freeform_reconfig.parallel_env(**kwargs)``, ``freeform_reconfig.env``
Versioned name         ``freeform_reconfig_v1`` (PettingZoo registry: ``FreeformReconfig-v1``)
Actions                continuous
Parallel API           yes
Agents                 ``["module_0", ..., "module_{N-1}"]`` (N = ``num_modules``, default 12)
Action space           ``Box(-1, 1, (3,), float32)``
Observation space      ``Box(-1, 1, (7 + 6 * max_neighbours,), float32)`` (43 by default; with
                       ``turn_taking_observations``, ``11 + 8 * max_neighbours``: 59)
Spaces depend on N     no: a policy trained with 12 modules runs with 24
=====================  ======================================================================

A freeform module (after FreeBOT) is a disk of diameter 1 that bonds to any module its surface
touches, at any point (no connector alignment), and moves by rolling over a bonded neighbour.
All modules are identical, share a policy and see only their surroundings (a Dec-POMDP).

Observations
    Local and fixed-size, see :mod:`freeform_reconfig.observations` for the table: the
    direction and squashed distance to the module's target slot; its bond count, done flag,
    share of its target bonds that hold and whether it rolled last step; and the
    ``max_neighbours`` nearest modules within ``sensing_radius`` (relative position, bonded?,
    moved last step?, done?, present), nearest first, zero-padded. With
    ``turn_taking_observations=True`` (off by default: the paper fixes no observation, and
    the default stays v1's) a turn-taking block follows: whether the module and each
    neighbour asked to go last step, how long the module has waited, a priority drawn per
    module and episode (the module's and its neighbours'), and whether it is a cut vertex of
    what it senses; the table and the reasons are in :mod:`freeform_reconfig.observations`.
    With ``observation_frame="slot"`` (default ``"world"``) a module observes its neighbours
    in its own slot frame (x toward its slot) and gives its velocity in that frame too.

Actions
    ``(vx, vy, go)``. ``go <= 0``: hold still this step (and so be available as a pivot for
    neighbours). ``go > 0``: roll with the desired velocity ``(vx, vy)`` in the world frame, in
    units of the largest step (``MAX_STEP_DISTANCE`` = 0.2 module diameters per step; the
    norm is capped at 1). The module rolls around a *pivot*: the bonded neighbour that holds
    still this step whose tangent is best aligned with the desired velocity; the velocity's
    projection on that tangent sets the rolling speed and direction. A module with no still
    bonded neighbour cannot move this step, so neighbours must take turns: who holds still
    lets others move. The separate ``go`` gate makes holding still as easy to choose (and to
    explore) as moving. Done modules hold still whatever their action; an agent missing from
    the action dict holds still. Values outside [-1, 1] are clipped, as Box users expect;
    NaN, inf (an int beyond float range too), a wrong shape or a value that is no real number
    (a string, even ``"1"``; a complex number) raise a ``ValueError`` naming the agent, and
    the world is left unchanged.

Rewards
    Eq. (1): ``R_i = c_p R_top + c_q R_geo - c_t`` (``topology_coef``, ``geometry_coef``,
    ``time_penalty``), see :mod:`freeform_reconfig.rewards`, less an optional
    ``conflict_penalty`` per conflict the module caused this step (default 0: the paper's
    reward). Each step's ``infos[agent]`` holds what the learners need and no agent can
    compute from its own observation:

    * ``mean_field_reward``: mean reward of the module's neighbours *of this step* (0 with
      none): the modules bonded to it at the step's start or at its end, the modules it met in
      a collision this step, and, with ``neighbour_radius`` > 0, all modules whose centres lie
      within it at the end. The paper's "average reward of neighbouring modular robots" is
      read as the robots whose reward this step's moves could touch: a neighbour the module
      broke off, or a mover it stopped by running into it, bears the cost of its move and so
      still counts (v0 took the neighbours after the step only, and missed exactly those).
      All four algorithms' neighbour signals come from this one field.
    * ``global_reward``: mean reward of all modules this step.
    * ``neighbours``: tuple of the module ids bonded to it (or within ``neighbour_radius``)
      in the state of the observation returned with these infos: the neighbours whose
      observations a critic may read beside the module's own (MFPPO).
    * ``conflicts``: ``{"collision": int, "loop": int, "break": int}`` caused this step.
    * ``done``: the module is on its slot and holds still.
    * ``episode_metrics`` (last step only): ``congruence``, ``topological_congruence``,
      ``conflict_rate`` (the paper's headline), ``collision_rate``, ``loop_rate``,
      ``break_rate``, the conflict counts per kind (``collision_count``, ...), measures of
      avoidance that do not saturate when every module must move (``conflicts_per_attempt``:
      conflicts over attempted moves, a step in which a module that is not done asks to go;
      ``conflicts_per_diameter``: conflicts over the diameters the modules travelled;
      ``moved_conflict_rate``: the conflict rate among the modules that moved at all; each also
      per kind, ``collision_per_attempt``, ``moved_break_rate``, ...), ``go_request_rate``
      (attempts over the module-steps begun not done: how seldom modules hold to serve as
      pivots; 1 if none ever does), ``frozen_tail`` (the share of the episode's steps after
      the last one in which any module rolled: how long the world stood still at the end, as a
      deterministic policy's does once its observations repeat; 1 if nothing ever rolled),
      ``attempts`` and
      ``diameters_travelled`` (totals over the modules), ``reconfiguration_time``, ``success``,
      and ``congruence_exact`` (0 when the search budget ``EPISODE_CONGRUENCE_REFINEMENTS``
      made ``congruence`` a lower bound: only at large N with few modules in place).

Conflicts (attributed to the module that caused them, see :mod:`freeform_reconfig.world`)
    Each has the consequence a physical swarm suffers. Collision: a mover penetrates another
    module; the contact stops the culprit and, when it was rolling, the module it struck (a
    struck module that stands is not displaced). Break: a move splits the structure; the move
    happens and the part cut off stays cut off (a lone module cannot move, having no pivot)
    until some module touches it again. Loop: a new bond the target lacks closes a cycle;
    counted only (a cycle locks no rolling: see :mod:`freeform_reconfig.world`). After every
    step no two modules overlap by more than ``OVERLAP_TOLERANCE`` (2% of a diameter). The
    conflict rate is the share of modules that caused at least one conflict in the episode;
    the per-kind rates count each kind alone.

Starting state
    The start configuration of the pair, as given. Target slots are fixed in the world at
    reset: the target is translated so that one module sits exactly on one slot, choosing the
    translation and the one-to-one module-to-slot assignment that leave the most modules
    within ``CONGRUENCE_TOLERANCE`` of their slot, and among those the least total distance
    (``scipy.optimize.linear_sum_assignment`` on distances with a penalty per module off its
    slot that outweighs any sum of distances). That assignment is the first; with
    ``reassign_slots`` (default) the modules that are not done re-share the free slots
    after every step by the least total distance (`reassign_free_slots`): a module that
    reaches a free slot gets it unless a sharing that gives it another one is shorter in all
    (rewards of a step use the assignment the step started with). The target is not
    rotated: its orientation is part of the task.

Termination
    ``termination="distributed"`` (default): each module decides from local information that
    it is done when it is within ``slot_tolerance`` of its slot; it then completes its move
    onto the slot (settles exactly on it, so the target bonds form) and holds still, but stays
    an agent (RLlib handles agents that leave mid-episode poorly). If settling would overlap a
    module, leave it bonded to nobody or split the structure, it is not done yet. The episode
    terminates for all when all are done, or when the target shape is formed, bonds included
    (congruence and topological congruence 1), by modules that all stand within
    ``SHAPE_CHECK_TOLERANCES`` (2) slot tolerances of their slots: a module short of its slot
    by more than one tolerance cannot settle (a neighbour is in the way, or settling would
    cut it off), and the swarm would otherwise go on colliding to the step limit with the
    shape done. ``termination="congruence"``: it terminates when the share of modules on their
    slots reaches ``congruence_threshold``. Truncation at ``max_steps``. ``success`` is
    termination, and the reconfiguration time the number of steps the episode took, so a
    success always has the time at which it succeeded and a truncated episode is never one.
    (v0 called an episode a success when the shape was formed anywhere, up to a rigid motion,
    at its end, and did not end it when the shape formed: such an episode went on to the step
    limit and reported a success at time 200.) Congruence
    (reported at the end) is the rigid-motion invariant :func:`freeform_reconfig.congruence`,
    the paper's graded measure of how close the end state came.

Arguments
    ``num_modules`` (12, at most ``MAX_MODULES`` = 1024), ``pair`` (a library name, a list of
    names sampled per episode, or ``"random"``; default ``"line_to_L"`` for 12 modules,
    ``"random"`` otherwise; a library pair at another size is the same pair of shapes scaled,
    see :func:`freeform_reconfig.library.shape`),
    ``pairs_file`` (JSON/YAML pairs, see ``PAIR_FILE_SCHEMA``; ``pair`` then names pairs of
    that file, default all), ``max_steps`` (200), ``topology_coef`` (1.0), ``geometry_coef``
    (1.0), ``time_penalty`` (0.01) (each at most ``MAX_REWARD_COEFFICIENT`` = 1e6),
    ``conflict_penalty`` (0.0: a number for every kind, or a mapping such as
    ``{"collision": 0.1, "break": 0.5}``, kinds left out cost 0; each at most
    ``MAX_REWARD_COEFFICIENT``), ``sensing_radius`` (3.0), ``max_neighbours`` (6),
    ``neighbour_radius`` (0.0: bonded only), ``termination`` ("distributed"),
    ``congruence_threshold`` (1.0), ``slot_tolerance`` (0.25), ``reassign_slots`` (True),
    ``turn_taking_observations`` (False; see Observations), ``observation_frame`` ("world";
    or "slot", see Observations), ``render_mode`` (None, "human",
    "rgb_array").

Version history
    v1: conflicts have physical consequences (a collision stops the struck mover too; a break
    really splits the structure; see :mod:`freeform_reconfig.world`); no state overlaps by more
    than 2% of a diameter (pair files too: ``OVERLAP_TOLERANCE`` was 5%); the mean-field
    signal's neighbours include the modules a move affected; ``success`` is termination and
    agrees with the reconfiguration time; the optional ``conflict_penalty``; the avoidance
    metrics (per attempt, per diameter, among movers). Observation and action spaces are v0's;
    the opt-in ``turn_taking_observations`` extends the observation and the opt-in
    ``observation_frame="slot"`` turns it and the action into each module's slot frame (their
    defaults leave both as they were).
    v0: first release.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from . import infos as keys
from . import library
from .configuration import Configuration, bonds_of, is_real_number, load_pairs_file
from .infos import CONFLICT_KINDS
from .metrics import CONGRUENCE_TOLERANCE, congruence
from .observations import (
    FRAMES,
    TurnTaking,
    observation_size,
    observe,
    out_of_frames,
    schedule_numbers,
    slot_frames,
)
from .rewards import RewardCoefficients, mean_field_rewards, module_rewards, target_bond_share
from .world import World

# Target placement counts the modules on slots under every anchor translation with a k-d tree
# whose radius is the tolerance times (1 + this): an upper bound on the exact count, however
# the two computations of a distance round (apart by ~1e-12 at MAX_COORDINATE).
PLACEMENT_BOUND_SLACK = 1e-9
# Hypotheses the congruence search may refine at an episode's end. Enough for the exact optimum
# at 12 modules and nearly always at 24; at 48 modules and more, end states with few modules
# in place would cost seconds to minutes exactly, so the metric is then the best of the most
# promising hypotheses, a lower bound, flagged in ``congruence_exact``.
# freeform_reconfig.congruence(...) without a budget gives the optimum for evaluation.
EPISODE_CONGRUENCE_REFINEMENTS = 1024
# Slot re-sharing skips the solver when the current sharing provably is its unique optimum
# (see holds_unique_optimal_sharing): any other sharing must cost more by this much per
# changed slot, far above the rounding of a sum of distances, far below any real difference.
SHARING_MARGIN = 1e-9
# Bellman-Ford rounds the certificate spends before it leaves a sharing to the solver: after
# one step the cheaper sharings, if any, are short cycles of the modules that moved.
SHARING_ROUNDS = 16
# The second certificate pays up to this many modules: with 12 it skips the solver in most
# worlds a step (random actions); from 48 on nearly every world holds a cheaper cycle, and the
# search cost more than the solves it saved (timed on the vector env, 384 slots; not
# committed).
SHARING_CERTIFICATE_MAX_MODULES = 24
TERMINATIONS = ("distributed", "congruence")
# The target shape formed a little off its world-fixed slots ends the episode too (a success):
# modules that stand short of their slots by more than the slot tolerance cannot settle, and
# would otherwise go on to the step limit with the shape done. Looked for (exactly, by
# congruence) once every module stands within this many slot tolerances of its slot.
SHAPE_CHECK_TOLERANCES = 2.0
ACTION_SIZE = 3  # (vx, vy, go)


class FreeformReconfigEnv(ParallelEnv):
    metadata = {
        "name": "freeform_reconfig_v1",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        num_modules: int = 12,
        pair: str | Sequence[str] | None = None,
        pairs_file: str | None = None,
        max_steps: int = 200,
        topology_coef: float = 1.0,
        geometry_coef: float = 1.0,
        time_penalty: float = 0.01,
        conflict_penalty: float | Mapping[str, float] = 0.0,
        sensing_radius: float = 3.0,
        max_neighbours: int = 6,
        neighbour_radius: float = 0.0,
        termination: str = "distributed",
        congruence_threshold: float = 1.0,
        slot_tolerance: float = CONGRUENCE_TOLERANCE,
        reassign_slots: bool = True,
        turn_taking_observations: bool = False,
        schedule_observation: bool = False,
        observation_frame: str = "world",
        render_mode: str | None = None,
    ):
        _check_arguments(
            num_modules=num_modules,
            max_steps=max_steps,
            max_neighbours=max_neighbours,
            coefficients={
                "topology_coef": topology_coef,
                "geometry_coef": geometry_coef,
                "time_penalty": time_penalty,
            },
            neighbour_radius=neighbour_radius,
            sensing_radius=sensing_radius,
            slot_tolerance=slot_tolerance,
            congruence_threshold=congruence_threshold,
            termination=termination,
            reassign_slots=reassign_slots,
        )
        _require_bool("turn_taking_observations", turn_taking_observations)
        _require_bool("schedule_observation", schedule_observation)
        if schedule_observation and not turn_taking_observations:
            raise ValueError(
                "schedule_observation needs turn_taking_observations=True: the schedule is "
                "keyed by the module's priority, which the turn-taking block draws"
            )
        if not isinstance(observation_frame, str) or observation_frame not in FRAMES:
            raise ValueError(
                f"observation_frame must be one of {FRAMES}, got {observation_frame!r}"
            )
        if render_mode is not None and (
            not isinstance(render_mode, str) or render_mode not in self.metadata["render_modes"]
        ):
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.num_modules = int(num_modules)
        self.max_steps = int(max_steps)
        self.coefficients = RewardCoefficients(
            float(topology_coef),
            float(geometry_coef),
            float(time_penalty),
            _conflict_penalties(conflict_penalty),
        )
        self.sensing_radius = float(sensing_radius)
        self.max_neighbours = int(max_neighbours)
        self.neighbour_radius = float(neighbour_radius)
        self.termination = termination
        self.congruence_threshold = float(congruence_threshold)
        self.slot_tolerance = float(slot_tolerance)
        self.reassign_slots = bool(reassign_slots)
        self.turn_taking_observations = bool(turn_taking_observations)
        self.schedule_observation = bool(schedule_observation)
        self.observation_frame = observation_frame
        self.render_mode = render_mode
        self._pairs, self._pair_names = _resolve_pairs(num_modules, pair, pairs_file)

        self.possible_agents = [f"module_{i}" for i in range(num_modules)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self._observation_space = spaces.Box(
            -1.0,
            1.0,
            (
                observation_size(
                    max_neighbours, self.turn_taking_observations, self.schedule_observation
                ),
            ),
            dtype=np.float32,
        )
        self._action_space = spaces.Box(-1.0, 1.0, (ACTION_SIZE,), dtype=np.float32)
        self.np_random = np.random.default_rng()
        self.world: World | None = None
        self._renderer = None

    # --- spaces ----------------------------------------------------------------------------

    @functools.cache  # noqa: B019 - one space object for all agents
    def observation_space(self, agent):
        return self._observation_space

    @functools.cache  # noqa: B019
    def action_space(self, agent):
        return self._action_space

    # --- public state ----------------------------------------------------------------------

    def configuration(self) -> Configuration:
        """Current positions (N x 2, module diameters) and bond set, module i in row i."""
        self._require_reset()
        return Configuration(self.world.positions.copy(), bonds_of(self.world.adjacency))

    def target_configuration(self) -> Configuration:
        """Target slots placed in the world, row i being module i's slot, and target bonds."""
        self._require_reset()
        return Configuration(
            self._target_slots[self._assignment], bonds_of(self.world.target_adjacency)
        )

    @property
    def pair_name(self) -> str:
        return self._pair_name

    @property
    def done_mask(self) -> np.ndarray:
        """Per module: on its slot and holding still."""
        return self._done

    @property
    def last_moved(self) -> np.ndarray:
        """Per module: it rolled in the last step."""
        return self._moved

    @property
    def last_step_neighbours(self) -> np.ndarray:
        """(N, N) bool: the last step's neighbourhood, over which ``mean_field_reward``
        averages (bonded at the step's start or end, met in a collision, or within
        ``neighbour_radius``; see the module docstring)."""
        return self._step_neighbours

    @property
    def last_contacts(self) -> np.ndarray:
        """(N, N) bool: i and j met in a contact that stopped a mover in the last step."""
        return self._contacts

    @property
    def last_conflicts(self) -> np.ndarray:
        """Per module and kind (``CONFLICT_KINDS``): conflicts it caused in the last step."""
        return self._step_conflicts

    # --- reset -----------------------------------------------------------------------------

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        name = self._pair_names[self.np_random.integers(len(self._pair_names))]
        if name == library.RANDOM_PAIR:
            start, target = library.random_pair(self.num_modules, self.np_random)
        else:
            start, target = self._pairs[name]
        self._pair_name = name
        self._target_slots, self._assignment = _place_target(start, target)
        self._target_slot_adjacency = target.adjacency()
        self.world = World(start.positions, self._module_target_adjacency())
        self.agents = self.possible_agents.copy()
        self.steps = 0
        self._moved = np.zeros(self.num_modules, dtype=bool)
        self._turns = new_turn_taking(
            self.num_modules, self.turn_taking_observations, self.np_random
        )
        self._refresh_geometry()
        self._done = np.zeros(self.num_modules, dtype=bool)
        self._settle_arrivals()
        self._update_assignment()
        self._settle_arrivals()
        self._conflict_counts = np.zeros((self.num_modules, len(CONFLICT_KINDS)), dtype=np.int64)
        self._step_conflicts = np.zeros_like(self._conflict_counts)
        self._attempts = np.zeros(self.num_modules, dtype=np.int64)
        self._open_steps = np.zeros(self.num_modules, dtype=np.int64)
        self._last_roll_step = 0  # the last step in which some module rolled (0: none yet)
        self._travelled = np.zeros(self.num_modules)
        self._succeeded = False
        self._shape_checked_at = np.full_like(self.world.positions, np.nan)  # never checked
        self._step_neighbours = np.zeros((self.num_modules, self.num_modules), dtype=bool)
        self._contacts = self._step_neighbours.copy()
        observations = self._observations()
        infos = {agent: {} for agent in self.agents}
        if self.render_mode == "human":
            self.render()
        return observations, infos

    # --- step: validate actions -> move -> bonds and conflicts -> rewards -> obs and infos ---

    def step(self, actions):
        conflicts, rewards, neighbours, finished, truncated = self._advance(actions)
        mean_field = mean_field_rewards(rewards, self._step_neighbours)
        global_reward = float(rewards.mean())

        agents = self.agents
        observations = self._observations()
        rows, columns = np.nonzero(neighbours)
        neighbour_ids = np.split(columns, np.cumsum(np.bincount(rows, minlength=len(agents)))[:-1])
        mean_field, conflict_rows, done = (
            mean_field.tolist(),
            conflicts.tolist(),
            self._done.tolist(),
        )
        infos = {}
        for i, agent in enumerate(agents):
            infos[agent] = {
                keys.MEAN_FIELD_REWARD: mean_field[i],
                keys.GLOBAL_REWARD: global_reward,
                keys.NEIGHBOURS: tuple(neighbour_ids[i].tolist()),
                keys.CONFLICTS: dict(zip(CONFLICT_KINDS, conflict_rows[i], strict=True)),
                keys.DONE: done[i],
            }
        if finished or truncated:
            metrics = self.episode_metrics()
            for agent in agents:
                infos[agent][keys.EPISODE_METRICS] = metrics
            self.agents = []
        reward_dict = dict(zip(agents, rewards.tolist(), strict=True))
        terminations = dict.fromkeys(agents, finished)
        truncations = dict.fromkeys(agents, truncated)
        if self.render_mode == "human":
            self.render()
        return observations, reward_dict, terminations, truncations, infos

    def step_state(self, actions) -> bool:
        """:meth:`step` without its outputs: the world, the slots, the conflicts and the
        episode's end advance exactly as in ``step``, but no observation, reward or info is
        made (a planner's copy of the env reads the state itself, and those cost a third of
        a step at 48 modules). Whether the episode terminated (the shape formed)."""
        _, _, _, finished, truncated = self._advance(actions)
        if finished or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return finished

    def _advance(self, actions):
        """The part of a step that changes the env's state: (conflicts per module, rewards,
        neighbours, finished, truncated)."""
        self._require_reset()
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        commands = self._validated_actions(actions)
        if self.observation_frame == "slot":  # the velocity was given in the slot frame
            commands[:, :2] = out_of_frames(commands[:, :2], *slot_frames(self._slot_offsets))
        done_at_start = self._done.copy()
        wants_to_move = (commands[:, 2] > 0) & ~done_at_start

        before_distance, before_share = self._slot_distance, self._bond_share
        positions_before, bonded_before = self.world.positions.copy(), self.world.adjacency
        outcome = self.world.step(commands[:, :2], wants_to_move)
        self.steps += 1
        self._moved = outcome.moving
        advance_turn_taking(self._turns, wants_to_move, outcome.moving)
        self._refresh_geometry()
        self._settle_arrivals()  # an arriving module completes its move onto its slot

        conflicts = np.stack([outcome.collisions, outcome.loops, outcome.breaks], axis=1)
        self._conflict_counts += conflicts
        self._step_conflicts = conflicts
        self._attempts += wants_to_move
        self._open_steps += ~done_at_start
        if outcome.moving.any():
            self._last_roll_step = self.steps
        self._travelled += np.linalg.norm(self.world.positions - positions_before, axis=1)

        rewards = module_rewards(
            self.coefficients,
            slot_distance_before=before_distance,
            slot_distance_after=self._slot_distance,
            bond_share_before=before_share,
            bond_share_after=self._bond_share,
            conflicts=conflicts,
        )
        neighbours = self._neighbours()
        self._contacts = outcome.contacts
        self._step_neighbours = neighbours | bonded_before | outcome.contacts

        if outcome.moving.any():  # nothing moved: the optimal sharing of slots stands
            self._update_assignment()
        if self.termination == "distributed":
            finished = bool(self._done.all()) or self._shape_formed_off_slots()
        else:
            share = np.mean(self._slot_distance <= self.slot_tolerance)
            finished = bool(share >= self.congruence_threshold)
        truncated = not finished and self.steps >= self.max_steps
        self._succeeded = finished
        return conflicts, rewards, neighbours, finished, truncated

    def _validated_actions(self, actions) -> np.ndarray:
        """(N, 3) array of clipped actions; zeros (hold still) for agents without one."""
        if not isinstance(actions, dict):
            raise ValueError(
                f"actions must be a dict agent -> action, got {type(actions).__name__}"
            )
        commands = np.zeros((self.num_modules, ACTION_SIZE))
        try:
            indices = [self._index[agent] for agent in actions]
            values = np.array(list(actions.values()))  # no dtype: it would parse "1" as 1.0
            well_formed = (
                values.dtype.kind in REAL_KINDS
                and values.shape == (len(indices), ACTION_SIZE)
                and np.isfinite(values).all()
            )
        except (KeyError, TypeError, ValueError):
            well_formed = False
        if well_formed:  # the hot path: one array, one check
            commands[indices] = values
        else:  # find the culprit for a message that names it
            for agent, action in actions.items():
                commands[self._checked_index(agent)] = _checked_action(agent, action)
        np.clip(commands, -1.0, 1.0, out=commands)
        # The box is clipped per axis; the velocity's norm is capped too so no direction moves
        # faster than another.
        velocities = commands[:, :2]
        norms = np.linalg.norm(velocities, axis=1, keepdims=True)
        np.divide(velocities, np.maximum(norms, 1.0), out=velocities)
        return commands

    def _checked_index(self, agent) -> int:
        if agent not in self._index:
            raise ValueError(f"action for unknown agent {agent!r}")
        return self._index[agent]

    # --- derived state ---------------------------------------------------------------------

    def _refresh_geometry(self) -> None:
        world = self.world
        self._slot_offsets = self._target_slots[self._assignment] - world.positions
        self._slot_distance = np.linalg.norm(self._slot_offsets, axis=1)
        self._bond_share = target_bond_share(world.adjacency, world.target_adjacency)

    def _module_target_adjacency(self) -> np.ndarray:
        return self._target_slot_adjacency[np.ix_(self._assignment, self._assignment)]

    def _update_assignment(self) -> None:
        """(Optionally) re-share the free slots among the modules that are not done.

        Modules are identical, so which module fills which slot is ours to choose. With
        ``reassign_slots`` the modules that are not done share the free slots by an optimal
        assignment after every step: a module that reaches a free slot first takes it, which
        frees the order of arrival (a fixed assignment can ask the first arrival to fill the
        top of a column that is not built yet). A module the new sharing puts within tolerance
        of its slot settles with the next step's move (at reset: at once).
        """
        if self.reassign_slots and not self._done.all():
            new = reassign_free_slots(
                self.world.positions, self._target_slots, self._assignment, ~self._done
            )
            if new is not None:
                self._assignment = new
                self.world.target_adjacency = self._module_target_adjacency()
                self._refresh_geometry()

    def _settle_arrivals(self) -> None:
        """Modules within ``slot_tolerance`` of their slot complete the move onto it and are done.

        Settling exactly on the slot is what makes a finished shape have its target bonds: a
        module stopping 0.1 short is "on its slot" yet may never touch its target neighbour.
        A module whose settling would overlap another or split the structure is not done yet.
        """
        arrived = np.flatnonzero(~self._done & (self._slot_distance <= self.slot_tolerance))
        if not len(arrived):
            return
        slots = self._target_slots[self._assignment]
        for module in arrived:
            self._done[module] = self.world.settle(module, slots[module])
        self._refresh_geometry()

    def _shape_formed_off_slots(self) -> bool:
        """The target shape is formed, bonds included, by modules that all stand within
        ``SHAPE_CHECK_TOLERANCES`` slot tolerances of their slots (some beyond one, so not all
        could settle). Checked exactly (congruence) only then, and only when the configuration
        changed since the last check."""
        near = self._slot_distance <= SHAPE_CHECK_TOLERANCES * self.slot_tolerance
        positions = self.world.positions
        if not near.all() or np.array_equal(positions, self._shape_checked_at):
            return False
        self._shape_checked_at = positions.copy()
        return shape_formed(self.configuration(), self.target_configuration())

    def _neighbours(self) -> np.ndarray:
        return self.world.adjacency | (self.world.distances <= self.neighbour_radius)

    def _observations(self) -> dict[str, np.ndarray]:
        obs = observe(
            offsets=self.world.offsets,
            distances=self.world.distances,
            adjacency=self.world.adjacency,
            slot_offsets=self._slot_offsets,
            done=self._done,
            moved=self._moved,
            target_bond_share=self._bond_share,
            sensing_radius=self.sensing_radius,
            max_neighbours=self.max_neighbours,
            turn_taking=self._turns if self.turn_taking_observations else None,
            frame=self.observation_frame,
        )
        if self.schedule_observation:
            schedule = schedule_numbers(self._turns.priority, np.asarray(self.steps))
            obs = np.concatenate([obs, schedule[:, None]], axis=-1)
        return dict(zip(self.possible_agents, obs, strict=True))

    def episode_metrics(self) -> dict[str, float]:
        """Congruence, conflicts and time of the episode so far (reported on the last step)."""
        self._require_reset()
        return episode_metrics(
            self.configuration(),
            self.target_configuration(),
            self._conflict_counts,
            self.steps,
            attempts=self._attempts,
            open_steps=self._open_steps,
            travelled=self._travelled,
            success=self._succeeded,
            last_roll_step=self._last_roll_step,
        )

    # --- rendering -------------------------------------------------------------------------

    def render(self):
        if self.render_mode is None:
            return None
        from .render import Renderer  # matplotlib only when rendering

        if self._renderer is None:
            self._renderer = Renderer()
        frame = self._renderer.draw(self)
        if self.render_mode == "rgb_array":
            return frame
        self._renderer.show(frame)
        return None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _require_reset(self) -> None:
        if self.world is None:
            raise RuntimeError("call reset() before using the environment")


# --- helpers --------------------------------------------------------------------------------


def shape_formed(configuration: Configuration, target: Configuration) -> bool:
    """The target shape formed, bonds included: congruence and topological congruence 1."""
    result = congruence(configuration, target, max_refinements=EPISODE_CONGRUENCE_REFINEMENTS)
    return result.congruence >= 1.0 and result.topological_congruence >= 1.0


def episode_metrics(
    configuration: Configuration,
    target: Configuration,
    conflict_counts: np.ndarray,
    steps: int,
    *,
    attempts: np.ndarray,
    open_steps: np.ndarray,
    travelled: np.ndarray,
    success: bool,
    last_roll_step: int,
    congruence_result=None,
) -> dict[str, float]:
    """The episode's metrics (see the module docstring for each key).

    From its final configuration, target (row i: module i's slot), conflicts caused per module
    and kind (N x 3, ``CONFLICT_KINDS``), its length, and per module the attempted moves (steps
    in which it asked to go while not done), the steps it began not done (``open_steps``) and
    the diameters it travelled; ``success``: it
    terminated (every module on its slot, or the congruence threshold reached);
    ``last_roll_step``: the last step in which some module rolled (0 if none ever did).
    ``congruence_result``: ``congruence(configuration, target, max_refinements=
    EPISODE_CONGRUENCE_REFINEMENTS)`` when the caller computed it already (the vector env
    scores the worlds that end together in one ``metrics.congruence_many`` call).
    """
    result = congruence_result
    if result is None:
        result = congruence(configuration, target, max_refinements=EPISODE_CONGRUENCE_REFINEMENTS)
    caused = conflict_counts > 0
    moved = travelled > 0
    total_attempts, total_travelled = float(attempts.sum()), float(travelled.sum())
    open_total = float(open_steps.sum())
    metrics = {
        keys.CONGRUENCE: result.congruence,
        keys.CONGRUENCE_EXACT: float(result.exact),
        keys.TOPOLOGICAL_CONGRUENCE: result.topological_congruence,
        keys.CONFLICT_RATE: float(caused.any(axis=1).mean()),
        keys.RECONFIGURATION_TIME: float(steps),
        keys.SUCCESS: float(success),
        keys.ATTEMPTS: total_attempts,
        keys.GO_REQUEST_RATE: total_attempts / open_total if open_total else 0.0,
        keys.FROZEN_TAIL: (steps - last_roll_step) / steps if steps else 0.0,
        keys.DIAMETERS_TRAVELLED: total_travelled,
    }

    def avoidance(counts, per_attempt, per_diameter, moved_rate):
        total = float(counts.sum())
        metrics[per_attempt] = total / total_attempts if total_attempts else 0.0
        metrics[per_diameter] = total / total_travelled if total_travelled else 0.0
        metrics[moved_rate] = float((counts[moved] > 0).mean()) if moved.any() else 0.0

    avoidance(
        conflict_counts.sum(axis=1),
        keys.CONFLICTS_PER_ATTEMPT,
        keys.CONFLICTS_PER_DIAMETER,
        keys.MOVED_CONFLICT_RATE,
    )
    for k, kind in enumerate(CONFLICT_KINDS):
        counts = conflict_counts[:, k]
        metrics[keys.kind_rate(kind)] = float((counts > 0).mean())
        metrics[keys.kind_count(kind)] = float(counts.sum())
        avoidance(
            counts,
            keys.kind_per_attempt(kind),
            keys.kind_per_diameter(kind),
            keys.moved_kind_rate(kind),
        )
    return metrics


def holds_nearest_free_slots(distances: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(...) bool: every free module holds the nearest of the free modules' slots.

    ``distances[..., i, j]``: from module i to the slot module j holds. Then the total distance
    is the sum of the row minima, a lower bound of any assignment: the sharing is optimal
    already, and the solver can be skipped (ties keep the current sharing, on every path).
    """
    nearest = np.where(free[..., None, :], distances, np.inf).min(axis=-1)
    own = np.diagonal(distances, axis1=-2, axis2=-1)
    return np.all(~free | (own <= nearest), axis=-1)


def holds_unique_optimal_sharing(distances: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(...) bool: the free modules' current sharing of their slots is the one optimum, by a
    margin, so ``linear_sum_assignment`` would return it unchanged and can be skipped.

    ``distances`` as in :func:`holds_nearest_free_slots`. Another sharing of the free slots
    differs from the current one by cycles (i takes j's slot, j takes k's, ..., back to i);
    each changes the total by the sum of ``distances[i, j] - distances[j, j]`` along it. So
    the current sharing is the unique optimum when no cycle of that graph weighs at most
    ``SHARING_MARGIN`` per arc: a Bellman-Ford search on the weights less that margin,
    batched over the leading axes, whose potentials settle within ``SHARING_ROUNDS``
    rounds. A sharing it cannot certify (a cheaper or tied sharing, or no settling in
    time) goes to the solver as before, so the assignment never differs from the solver's:
    a certified sharing beats every other by more than the solver's rounding.
    """
    own = np.diagonal(distances, axis1=-2, axis2=-1)
    both = free[..., :, None] & free[..., None, :]
    # into[..., j, i]: the weight of the arc i -> j (i takes j's slot), rows reduced fastest
    into = np.where(both, distances - own[..., None, :] - SHARING_MARGIN, np.inf).swapaxes(-1, -2)
    n = distances.shape[-1]
    diagonal = np.arange(n)
    into[..., diagonal, diagonal] = np.inf
    lead = free.shape[:-1]
    into, free = into.reshape(-1, n, n), free.reshape(-1, n)
    # a cheaper swap of two slots is the common cycle: those graphs fail at once
    certified = ~np.any(into + into.swapaxes(-1, -2) < 0, axis=(-2, -1))
    # Bellman-Ford from a virtual source, each round on the graphs still unsettled: a graph
    # none of whose potentials drop has feasible potentials, so no negative cycle
    open_ = np.flatnonzero(certified)
    into = into[open_]
    potentials = np.zeros((len(open_), n))
    for _ in range(min(n, SHARING_ROUNDS)):
        relaxed = np.minimum(potentials, (potentials[:, None, :] + into).min(axis=-1))
        unsettled = np.any(relaxed < potentials, axis=-1)
        open_, into, potentials = open_[unsettled], into[unsettled], relaxed[unsettled]
        if not len(open_):
            break
    certified[open_] = False  # not settled in time: left to the solver
    return certified.reshape(lead)


def sharing_is_optimal(distances: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(...) bool: the solver would keep the free modules' current sharing of their slots.

    Either certificate: :func:`holds_nearest_free_slots` (which also keeps a sharing tied
    with another, on every path) or, up to ``SHARING_CERTIFICATE_MAX_MODULES``,
    :func:`holds_unique_optimal_sharing`, run only on the graphs the first leaves open.
    """
    optimal = np.array(holds_nearest_free_slots(distances, free))
    open_ = ~optimal & free.any(axis=-1)
    if distances.shape[-1] <= SHARING_CERTIFICATE_MAX_MODULES and open_.any():
        optimal[open_] = holds_unique_optimal_sharing(distances[open_], free[open_])
    return optimal


def reassign_free_slots(positions: np.ndarray, slots: np.ndarray, assignment: np.ndarray, free):
    """The optimal sharing of the free modules' slots among them (a new assignment array), or
    None when the current one is optimal already (see :func:`sharing_is_optimal`)."""
    free_modules = np.flatnonzero(free)
    free_slots = assignment[free_modules]
    costs = cdist(positions[free_modules], slots[free_slots])
    if sharing_is_optimal(costs, np.ones(len(free_modules), dtype=bool)):
        return None
    _, columns = linear_sum_assignment(costs)
    if np.all(columns == np.arange(len(free_modules))):
        return None
    new = assignment.copy()
    new[free_modules] = free_slots[columns]
    return new


# numpy dtype kinds of real numbers: bool, signed and unsigned int, float (as a Box contains)
REAL_KINDS = "biuf"


def real_array(value) -> np.ndarray | None:
    """``value`` as a float64 array when it holds real numbers only, else None.

    Real: bool, int and float (numpy or Python). ``np.asarray(value, dtype=float)`` alone
    would parse the string "1" as 1.0, drop an imaginary part with a warning, and raise
    ``OverflowError`` for a Python int beyond float range: such an int becomes +-inf here
    (not finite, as the env's number arguments read it), strings and complex numbers are no
    numbers.
    """
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError, OverflowError):  # ragged nesting, odd objects
        return None
    if raw.dtype.kind in REAL_KINDS:
        return raw.astype(np.float64)
    # an object array: Python ints beyond int64 (or None, str, ... beside numbers)
    if raw.dtype.kind != "O" or not all(
        isinstance(x, (int, float, np.integer, np.floating)) for x in raw.flat
    ):
        return None
    return np.array([_float_or_infinity(x) for x in raw.flat]).reshape(raw.shape)


def _float_or_infinity(number) -> float:
    try:
        return float(number)
    except OverflowError:
        return float("inf") if number > 0 else float("-inf")


def _checked_action(agent, action) -> np.ndarray:
    value = real_array(action)
    if value is None:
        raise ValueError(f"action of {agent!r} is not numeric: {action!r}")
    if value.shape != (ACTION_SIZE,):
        raise ValueError(
            f"action of {agent!r} must have shape ({ACTION_SIZE},), got shape {value.shape}: "
            f"{action!r}"
        )
    if not np.all(np.isfinite(value)):
        raise ValueError(f"action of {agent!r} is not finite: {value.tolist()}")
    return value


def _place_target(start: Configuration, target: Configuration):
    """Target slots placed in the world, and the first module -> slot assignment.

    Among the translations that put one module exactly on one slot (every module on every
    slot), the one whose one-to-one assignment leaves the most modules within
    ``CONGRUENCE_TOLERANCE`` of their slot, and among those the least total distance. Moving
    few modules far is what reconfiguration is about; a least-distance placement would instead
    ask every module to shuffle along by one.

    Nothing that could win is pruned. Modules (and slots) lie at least ``MIN_CENTRE_DISTANCE``
    apart, over twice the tolerance, so under a translation a module is within tolerance of at
    most one slot: the modules on slots are those with a slot within tolerance, and one k-d
    tree count over the anchor offsets bounds every candidate's count from above (see
    ``PLACEMENT_BOUND_SLACK``). Candidates are scored exactly in the order of that bound, then
    of a lower bound on their total distance (:func:`_distance_lower_bounds`), and skipped
    once neither bound can beat the best; the solver runs only where the distance matrix's
    row and column minima leave it a chance. Totals equal within 1e-9 (symmetric shapes) go
    to the first candidate in the order of count, then translation.
    """
    points, slots = start.positions, target.positions
    n = len(points)
    offsets = (points[:, None, :] - slots[None, :, :]).reshape(-1, 2)  # row m * n + slot
    # one rounding of the same translation reached from different anchors
    candidates = np.unique(offsets.round(9), axis=0)
    radius = CONGRUENCE_TOLERANCE * (1 + PLACEMENT_BOUND_SLACK)
    bounds = cKDTree(offsets).query_ball_point(candidates, radius, return_length=True)
    rank = np.empty(len(candidates), dtype=np.int64)  # ties go to the lowest rank
    rank[np.argsort(-bounds, kind="stable")] = np.arange(len(candidates))
    lower = _distance_lower_bounds(points, slots, candidates)

    best = None  # (on-slot count, total distance, rank, placed slots, assignment)
    for index in np.lexsort((lower, -bounds)):
        if best is not None and bounds[index] < best[0]:
            break  # in the order of the count bound: none left can reach the best count
        if best is not None and bounds[index] == best[0] and lower[index] > best[1] + 1e-9:
            continue  # at most the best count, and farther than the best total
        placed = slots + candidates[index]
        distances = cdist(points, placed)
        on_slot = distances <= CONGRUENCE_TOLERANCE
        count = int(np.count_nonzero(on_slot))
        reduced = max(distances.min(axis=1).sum(), distances.min(axis=0).sum())
        if best is not None and (
            count < best[0] or (count == best[0] and reduced > best[1] + 1e-9)
        ):
            continue
        # a module off its slot costs more than any difference of distance sums: the solver
        # keeps every module on its slot (the most), then minimises the total distance
        off_slot_penalty = n * distances.max() + 1.0
        costs = distances + np.where(on_slot, 0.0, off_slot_penalty)
        rows, columns = linear_sum_assignment(costs)
        count = int(on_slot[rows, columns].sum())
        total = float(distances[rows, columns].sum())
        if (
            best is None
            or count > best[0]
            or (count == best[0] and total < best[1] - 1e-9)
            or (count == best[0] and total <= best[1] + 1e-9 and rank[index] < best[2])
        ):
            best = (count, total, rank[index], placed, columns)
    return best[3], best[4]


def _distance_lower_bounds(points, slots, translations):
    """Per translation t, a lower bound on the total distance of any one-to-one assignment of
    ``points`` to ``slots + t``.

    Along a direction u the assignment's distances are at least the projected gaps, and the
    least sum of projected gaps matches the sorted projections: L_u(t) = sum_k |a_k - u.t|
    with a_k the k-th smallest projected point less the k-th smallest projected slot, convex
    and piecewise linear in u.t (prefix sums). A distance is also at least the sum of its
    two coordinates' magnitudes over sqrt 2, so for the axes (u, v) of a frame the bound is
    max(L_u, L_v, (L_u + L_v) / sqrt 2); the axes and the axes turned by 45 degrees.
    """
    bound = np.zeros(len(translations))
    for angle in (0.0, np.pi / 4):
        pair = []
        for direction in (angle, angle + np.pi / 2):
            u = np.array([np.cos(direction), np.sin(direction)])
            gaps = np.sort(np.sort(points @ u) - np.sort(slots @ u))
            prefix = np.concatenate([[0.0], np.cumsum(gaps)])
            shift = translations @ u
            below = np.searchsorted(gaps, shift)  # gaps[:below] < shift
            pair.append(
                shift * below
                - prefix[below]
                + (prefix[-1] - prefix[below])
                - shift * (len(gaps) - below)
            )
        bound = np.maximum.reduce([bound, pair[0], pair[1], (pair[0] + pair[1]) / np.sqrt(2)])
    return bound


def _resolve_pairs(num_modules, pair, pairs_file):
    if pairs_file is not None:
        pairs = load_pairs_file(pairs_file)  # checks that pairs_file is a path
        where = f"pairs_file {str(pairs_file)!r}"
        if library.RANDOM_PAIR in pairs:
            # pair="random" (and so this name) means a fresh random pair every episode
            raise ValueError(
                f"{where}: the pair name {library.RANDOM_PAIR!r} is reserved for random pairs; "
                "rename that pair"
            )
    else:
        pairs = None  # built below, at num_modules, for the names asked for
        where = "the built-in library"
    if pair is None:
        if pairs_file is not None:
            names = list(pairs)
        else:
            names = [library.DEFAULT_PAIR if num_modules == 12 else library.RANDOM_PAIR]
    elif isinstance(pair, str):
        names = [pair]
    elif isinstance(pair, (list, tuple)):  # ordered: episodes draw from it by index
        names = list(pair)
        if not names:
            raise ValueError("pair: an empty list of pair names")
        for k, name in enumerate(names):
            if not isinstance(name, str):
                raise ValueError(
                    f"pair: entry {k} of the list must be a pair name (str), got "
                    f"{type(name).__name__} {name!r}"
                )
    else:
        raise ValueError(
            f"pair must be a pair name (str) or a list of pair names, got "
            f"{type(pair).__name__} {pair!r}"
        )
    if pairs is None:
        pairs = {}
        for name in names:
            if name in library.PAIRS and name not in pairs:
                try:  # the library's shapes, scaled
                    pairs[name] = library.pair(name, num_modules)
                except ValueError as error:
                    raise ValueError(f"pair {name!r} at {num_modules} modules: {error}") from None
    for name in names:
        if name == library.RANDOM_PAIR:
            continue
        if name not in pairs:
            raise ValueError(
                f"pair: unknown pair name {name!r} in {where}; known: "
                f"{sorted(pairs if pairs_file is not None else library.PAIRS)} and "
                f"{library.RANDOM_PAIR!r}"
            )
        size = pairs[name][0].num_modules
        if size != num_modules:  # (only a pairs file's pairs have a size of their own)
            raise ValueError(
                f"{where}, pair {name!r} has {size} modules but num_modules is {num_modules}; "
                f"use a library pair (built at any size) or pair='random' for other sizes"
            )
    return pairs, names


# Largest max_neighbours: the observation has 7 + 6 * max_neighbours entries per module, and
# no more than ~1000 modules fit within even a 15-diameter sensing radius (by area), so a
# larger value can only be padding or a typo (1e9 would ask for tens of gigabytes).
MAX_NEIGHBOURS = 1024
# Largest num_modules: reset places the target among N^2 candidate offsets (and a random pair
# of 1024 modules already takes a minute to set up on the project's 2-core machine), so 10**9,
# a typo, would exhaust memory instead of failing.
MAX_MODULES = 1024
# Largest reward coefficient: each term of eq. (1) is of order 1 per step, so a larger weight
# is a slip, and near float's limit (1e308) the rewards and their means overflow to inf.
MAX_REWARD_COEFFICIENT = 1e6


def new_turn_taking(num_modules: int, enabled: bool, rng: np.random.Generator) -> TurnTaking:
    """The turn-taking state of a new episode (`observations` says what it is for): nobody
    asked to go or waited yet; the priorities are drawn from the episode's generator, after
    the pair, and only when the observation has them (so the option off leaves v1's random
    stream as it was)."""
    priority = rng.uniform(-1.0, 1.0, num_modules) if enabled else np.zeros(num_modules)
    return TurnTaking(
        requested=np.zeros(num_modules, dtype=bool),
        waited=np.zeros(num_modules, dtype=np.int64),
        priority=priority.astype(np.float32),
    )


def advance_turn_taking(turns: TurnTaking, requested: np.ndarray, moved: np.ndarray) -> None:
    """After a step: who asked to go, and the waits (reset by a roll, else one step longer)."""
    turns.requested = requested.copy()
    turns.waited = np.where(moved, 0, turns.waited + 1)


def _check_arguments(
    *,
    num_modules,
    max_steps,
    max_neighbours,
    coefficients,
    neighbour_radius,
    sensing_radius,
    slot_tolerance,
    congruence_threshold,
    termination,
    reassign_slots,
) -> None:
    """Refuse a bad constructor argument with a ValueError that leads with its name."""
    _require_int("num_modules", num_modules, minimum=2)
    if num_modules > MAX_MODULES:
        raise ValueError(f"num_modules must be at most {MAX_MODULES}, got {num_modules!r}")
    _require_int("max_steps", max_steps, minimum=1)
    _require_int("max_neighbours", max_neighbours, minimum=1, maximum=MAX_NEIGHBOURS)
    for name, value in [*coefficients.items(), ("neighbour_radius", neighbour_radius)]:
        _require_number(name, value, positive=False)
    for name, value in coefficients.items():
        if value > MAX_REWARD_COEFFICIENT:
            raise ValueError(f"{name} must be at most {MAX_REWARD_COEFFICIENT:g}, got {value!r}")
    _require_number("sensing_radius", sensing_radius, positive=True)
    _require_number("slot_tolerance", slot_tolerance, positive=True)
    _require_number("congruence_threshold", congruence_threshold, positive=True)
    if congruence_threshold > 1:
        raise ValueError(f"congruence_threshold must lie in (0, 1], got {congruence_threshold}")
    # the str check first: `in` on a numpy array would raise its own ambiguous-truth error
    if not isinstance(termination, str) or termination not in TERMINATIONS:
        raise ValueError(f"termination must be one of {TERMINATIONS}, got {termination!r}")
    _require_bool("reassign_slots", reassign_slots)


def _conflict_penalties(value) -> tuple[float, float, float]:
    """``conflict_penalty`` as one cost per kind (``CONFLICT_KINDS`` order)."""
    if isinstance(value, Mapping):
        unknown = sorted(str(k) for k in value if k not in CONFLICT_KINDS)
        if unknown:
            raise ValueError(
                f"conflict_penalty: unknown conflict kind(s) {unknown}; "
                f"known: {list(CONFLICT_KINDS)}"
            )
        costs = [value.get(kind, 0.0) for kind in CONFLICT_KINDS]
        names = [f"conflict_penalty[{kind!r}]" for kind in CONFLICT_KINDS]
    else:
        costs, names = [value] * len(CONFLICT_KINDS), ["conflict_penalty"] * len(CONFLICT_KINDS)
    for name, cost in zip(names, costs, strict=True):
        _require_number(name, cost, positive=False)
        if cost > MAX_REWARD_COEFFICIENT:
            raise ValueError(f"{name} must be at most {MAX_REWARD_COEFFICIENT:g}, got {cost!r}")
    return tuple(float(cost) for cost in costs)


def _require_int(name: str, value, *, minimum: int, maximum: int | None = None) -> None:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok or value < minimum or (maximum is not None and value > maximum):
        bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ValueError(f"{name} must be an integer {bound}, got {value!r}")


def _require_number(name: str, value, *, positive: bool) -> None:
    ok = is_real_number(value)  # not bool (True is no coefficient), complex, str or arrays
    if ok:
        try:
            number = float(value)
        except OverflowError:  # an int beyond float range is not finite here
            number = float("inf")
        ok = np.isfinite(number) and (number > 0 if positive else number >= 0)
    if not ok:
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")


def _require_bool(name: str, value) -> None:
    # a flag: bool(value) would read "no", [0] and 2 as True
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
