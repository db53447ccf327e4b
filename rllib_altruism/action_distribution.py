"""Action distributions for the env's ``(vx, vy, go)`` action, and the catalog that picks one.

RLlib's default for a ``Box`` action is a diagonal Gaussian over all three entries, with a
state-dependent log-std that a fresh network puts near 0 (std 1). On the ``[-1, 1]`` box that
makes most sampled velocities saturate and makes ``go`` (its sign) close to a coin flip, and
PPO then spends its updates on that noise rather than on the mean action. Two alternatives,
chosen with ``model_config["action_distribution"]``:

``"gaussian"`` (the default: RLlib's `TorchDiagGaussian`)
    Optionally started narrower with ``model_config["initial_log_std"]``: the log-std
    outputs' bias starts there, so the first policy samples ``N(mean, exp(initial_log_std))``.

    ``model_config["log_std_schedule"]`` (with ``free_log_std: True``) makes the log-std a
    schedule instead of a learned parameter: ``[[world_steps, log_std], ...]``, linear in
    between and constant beyond the ends (`log_std_at`); PPO gets no gradient for it, and
    `rllib_altruism.callbacks` sets it after every iteration from the world steps sampled so
    far. Why: trained with RLlib's learned noise, a policy seldom meets the fixed points its
    mode falls into in this deterministic world (`benchmarks/freeze_diagnosis.py`), so it is
    never taught to leave them; a noise that shrinks towards the end of training puts the
    policy's late episodes close to its deterministic ones.

``"gated"`` (`GatedGaussian`)
    The action's structure made explicit: ``go`` is a Bernoulli decision and the velocity a
    diagonal Gaussian that exists only when the module goes. As a mixed distribution::

        p(hold)          = 1 - q                    action (0, 0, -1)
        p(go, v) dv      = q N(v; mu, sigma) dv     action (vx, vy, +1)

    with ``q = sigmoid(logit)``. Its log-probability, entropy and KL follow from that density
    (below); a held step carries no velocity, so no gradient pushes the velocity head where
    the velocity did nothing. The mode is ``go`` iff ``q > 1/2``, with the mean velocity.
    ``initial_log_std`` sets the velocity's starting log-std here too.

`NeighbourPPOCatalog` is the family's catalog (`NeighbourPPOConfig` puts it in the RLModule
spec); RLlib's RLModule takes its action distribution, and its policy head's width, from the
catalog, so training, sampling and `evaluate` read the same class.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from ray.rllib.algorithms.ppo.ppo_catalog import PPOCatalog
from ray.rllib.core.distribution.distribution import Distribution
from ray.rllib.core.distribution.torch.torch_distribution import TorchDeterministic
from ray.rllib.utils.annotations import override
from ray.rllib.utils.framework import try_import_torch

torch, nn = try_import_torch()

# ---- model_config keys ----
MODEL_ACTION_DISTRIBUTION = "action_distribution"
MODEL_INITIAL_LOG_STD = "initial_log_std"
MODEL_LOG_STD_SCHEDULE = "log_std_schedule"

GAUSSIAN = "gaussian"
GATED = "gated"
ACTION_DISTRIBUTIONS = (GAUSSIAN, GATED)

VELOCITY_SIZE = 2  # (vx, vy)
GO_INDEX = 2  # the action's go entry
GO, HOLD = 1.0, -1.0  # the go entry of a sampled action (the env reads go > 0 as go)
# The Gaussian's log-std stays inside RLlib's default clip (log_std_clip_param = 20).
LOG_STD_BOUND = 20.0


class GatedGaussian(Distribution):
    """Bernoulli ``go`` times a Gaussian velocity that exists only when going (module doc).

    Inputs (``from_logits``): ``[..., 5]`` = mean vx, mean vy, log-std vx, log-std vy, go logit.
    """

    def __init__(self, loc: torch.Tensor, log_std: torch.Tensor, go_logit: torch.Tensor):
        super().__init__()
        self.loc = loc
        self.log_std = torch.clamp(log_std, -LOG_STD_BOUND, LOG_STD_BOUND)
        self.go_logit = go_logit
        self._velocity = torch.distributions.Normal(loc, self.log_std.exp(), validate_args=False)
        self._go = torch.distributions.Bernoulli(logits=go_logit, validate_args=False)

    @property
    def go_probability(self) -> torch.Tensor:
        return torch.sigmoid(self.go_logit)

    @staticmethod
    def _going(value: torch.Tensor) -> torch.Tensor:
        return (value[..., GO_INDEX] > 0).to(value.dtype)

    def _action(self, going: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        velocity = velocity * going.unsqueeze(-1)  # a held step carries no velocity
        go = torch.where(going > 0, GO, HOLD).to(velocity.dtype)
        return torch.cat([velocity, go.unsqueeze(-1)], dim=-1)

    @override(Distribution)
    def sample(self, *, sample_shape=None, **kwargs) -> torch.Tensor:
        shape = sample_shape if sample_shape is not None else torch.Size()
        return self._action(self._go.sample(shape), self._velocity.sample(shape))

    @override(Distribution)
    def rsample(self, *, sample_shape=None, **kwargs) -> torch.Tensor:
        raise NotImplementedError("GatedGaussian has a discrete part: no reparameterised sample")

    @override(Distribution)
    def logp(self, value: torch.Tensor, **kwargs) -> torch.Tensor:
        going = self._going(value)
        velocity_logp = self._velocity.log_prob(value[..., :VELOCITY_SIZE]).sum(-1)
        return self._go.log_prob(going) + going * velocity_logp

    @override(Distribution)
    def entropy(self, **kwargs) -> torch.Tensor:
        # H = H(go) + q H(velocity): the velocity is drawn only with probability q
        velocity_entropy = self._velocity.entropy().sum(-1)
        return self._go.entropy() + self.go_probability * velocity_entropy

    @override(Distribution)
    def kl(self, other: GatedGaussian, **kwargs) -> torch.Tensor:
        # KL(p || p') = KL(go || go') + q KL(velocity || velocity') (chain rule of the KL)
        go_kl = torch.distributions.kl.kl_divergence(self._go, other._go)
        velocity_kl = torch.distributions.kl.kl_divergence(self._velocity, other._velocity)
        return go_kl + self.go_probability * velocity_kl.sum(-1)

    @staticmethod
    @override(Distribution)
    def required_input_dim(space: gym.Space, **kwargs) -> int:
        _check_action_space(space)
        return 2 * VELOCITY_SIZE + 1

    @classmethod
    @override(Distribution)
    def from_logits(cls, logits: torch.Tensor, **kwargs) -> GatedGaussian:
        loc = logits[..., :VELOCITY_SIZE]
        log_std = logits[..., VELOCITY_SIZE : 2 * VELOCITY_SIZE]
        return cls(loc=loc, log_std=log_std, go_logit=logits[..., 2 * VELOCITY_SIZE])

    @override(Distribution)
    def to_deterministic(self) -> TorchDeterministic:
        going = (self.go_logit > 0).to(self.loc.dtype)
        return TorchDeterministic(loc=self._action(going, self.loc))


def _check_action_space(space: gym.Space) -> None:
    if not (isinstance(space, gym.spaces.Box) and space.shape == (VELOCITY_SIZE + 1,)):
        raise ValueError(
            f"action_distribution={GATED!r} needs the env's (vx, vy, go) Box action of shape "
            f"({VELOCITY_SIZE + 1},), got {space}"
        )


def log_std_outputs(distribution: str, action_space: gym.Space) -> slice:
    """Which of the policy head's outputs are log-stds, for ``initial_log_std``."""
    size = int(np.prod(action_space.shape))
    if distribution == GATED:
        return slice(VELOCITY_SIZE, 2 * VELOCITY_SIZE)
    return slice(size, 2 * size)  # RLlib's Gaussian: [means, log-stds]


def check_log_std_schedule(schedule: object) -> list[tuple[float, float]]:
    """``[[world_steps, log_std], ...]`` as points, or a ``ValueError`` naming the fault: at
    least one point, world steps from 0 and non-decreasing, log-stds finite numbers inside
    ``(-LOG_STD_BOUND, LOG_STD_BOUND)``."""
    key = f"model_config['{MODEL_LOG_STD_SCHEDULE}']"
    try:
        points = [(float(steps), float(value)) for steps, value in schedule]  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(
            f"{key} must be a list of [world_steps, log_std] pairs, got {schedule!r}"
        ) from None
    if not points:
        raise ValueError(f"{key} is empty: give at least one [world_steps, log_std] pair")
    steps = [s for s, _ in points]
    if steps[0] < 0 or bool(np.any(np.diff(steps) < 0)):
        raise ValueError(
            f"{key}: world steps must start at 0 or later and not decrease, got {steps}"
        )
    for _, value in points:
        if not np.isfinite(value) or not -LOG_STD_BOUND < value < LOG_STD_BOUND:
            raise ValueError(
                f"{key}: log-std {value!r} is not a number in "
                f"(-{LOG_STD_BOUND:g}, {LOG_STD_BOUND:g})"
            )
    return points


def log_std_at(schedule, world_steps: float) -> float:
    """The schedule's log-std after ``world_steps`` world steps (linear between its points,
    the end values beyond them)."""
    points = check_log_std_schedule(schedule)
    return float(np.interp(world_steps, [s for s, _ in points], [v for _, v in points]))


def check_action_distribution(name: object) -> str:
    if name not in ACTION_DISTRIBUTIONS:
        raise ValueError(
            f"model_config['{MODEL_ACTION_DISTRIBUTION}'] is {name!r}; "
            f"expected one of {list(ACTION_DISTRIBUTIONS)}"
        )
    return str(name)


class NeighbourPPOCatalog(PPOCatalog):
    """PPO's catalog with the action distribution of ``model_config["action_distribution"]``
    and the policy head's log-std bias started at ``model_config["initial_log_std"]``."""

    def _distribution_name(self) -> str:
        return check_action_distribution(
            self._model_config_dict.get(MODEL_ACTION_DISTRIBUTION, GAUSSIAN)
        )

    @override(PPOCatalog)
    def get_action_dist_cls(self, framework: str):
        if self._distribution_name() == GATED:
            _check_action_space(self.action_space)
            return GatedGaussian
        return super().get_action_dist_cls(framework=framework)

    @override(PPOCatalog)
    def build_pi_head(self, framework: str):
        head = super().build_pi_head(framework=framework)
        schedule = self._model_config_dict.get(MODEL_LOG_STD_SCHEDULE)
        if schedule is not None:
            # NeighbourPPOConfig.validate has checked it: free_log_std, the gaussian, the points
            with torch.no_grad():
                head.log_std.fill_(log_std_at(schedule, 0))
            # a schedule, not a parameter PPO moves: its gradient is always zero (so Adam's
            # moments stay zero and it never steps)
            head.log_std.register_hook(torch.zeros_like)
            return head
        initial_log_std = self._model_config_dict.get(MODEL_INITIAL_LOG_STD)
        if initial_log_std is None:
            return head
        if self._model_config_dict.get("free_log_std"):
            with torch.no_grad():
                head.log_std.fill_(float(initial_log_std))
            return head
        output_layer = [layer for layer in head.modules() if isinstance(layer, nn.Linear)][-1]
        with torch.no_grad():
            output_layer.bias[log_std_outputs(self._distribution_name(), self.action_space)] = (
                float(initial_log_std)
            )
        return head
