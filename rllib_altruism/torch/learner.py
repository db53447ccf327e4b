"""The torch side of the NeighbourPPO learner: the extra value losses and the meta-step maths.

Loss. PPO's arithmetic as RLlib's `PPOTorchLearner` has it (clipped surrogate on
``Postprocessing.ADVANTAGES``, the mixed standardised advantage `NeighbourAdvantages` wrote;
entropy bonus; KL penalty; clipped squared value error), with one change: the policy terms
average over the rows that acted (`columns.ACTED`: the robot was not done before the step), the
value terms over every row of the batch. Added to it:
``mean_field_vf_loss_coeff * L_MF + global_vf_loss_coeff * L_G``, each a squared error of its
head clipped at ``vf_clip_param`` exactly like PPO's own value loss.

Meta step (first order, as CoPO updates its LCF; Peng et al. 2021, decisionforce/CoPO). One PPO
update moves the policy roughly as ``theta' = theta + eta * grad_theta E[log pi_theta * A(w)]``
where ``w`` is alpha (or the LCF parameters) and ``A(w)`` the mixed advantage. The chain rule
for the global objective ``J_G`` (eq. (4), estimated by the clipped surrogate on A_G) gives

    dJ_G(theta')/dw  ~  eta * E_rows[ s_r * dA_r/dw ],
    s_r = grad_theta J_G(theta') . grad_theta log pi_theta(a_r | s_r)     (theta = old params)

``s_r`` is computed exactly for all rows with two backward passes (a double-backward through a
dummy per-row weight), so the cost does not grow with the number of robots. Then the meta
objective ``M(w) = mean_acted(s * standardise(A(w)))`` (over the rows that acted, as the update)
is differentiated with respect to ``w`` by autograd through `mixing.mix_advantages` and the
standardisation (the update used the standardised mix, and its mean and std depend on ``w``),
and Adam takes one ascent step; alpha is clamped into ``alpha_bounds``. With AltruismPPO's
``alpha_sharing="shared"`` the gradient is first replaced, robot by robot, by its mean over
the N robots: the derivative of ``M`` in one alpha tied across all robots, divided by N (Adam
is indifferent to that scale), so every alpha takes the same step and equal alphas stay equal
(their Adam moments are equal too). The scalar ``eta`` is
a positive constant that Adam's normalisation absorbs. Adam's moments are part of the
learner's state (`META_OPTIMIZER_STATE`, beside RLlib's optimiser state), so a restored run
continues exactly; alpha itself is in the RLModule state.

CoPO's ``w`` is its LCF distribution ``[atanh(mean), log(std)]`` (units of pi/2). Each row's
advantage was mixed with the LCF its robot drew for the episode and observed
(`rllib_altruism.connectors.lcf_observation`); the meta step uses the same per-row LCFs,
re-expressed as draws of the current distribution with their noise held fixed
(`_reparameterised_lcf`), so ``dA_r/dw`` reaches the mean (d phi_r/d mean = 1) and the std
(d phi_r/d std = eps_r) through the row's own phi. That is the first-order form above with
per-row phi; CoPO's reference (``meta_update`` in copo_code/copo/torch_copo/algo_copo.py)
instead multiplies two batch means (the parameter-gradient product by the minibatch's mean
coordinated advantage), draws fresh LCF noise in the meta step (``rsample``) and holds the
standardisation statistics fixed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import tree
from ray.rllib.algorithms.ppo.ppo import (
    LEARNER_RESULTS_KL_KEY,
    LEARNER_RESULTS_VF_EXPLAINED_VAR_KEY,
    LEARNER_RESULTS_VF_LOSS_UNCLIPPED_KEY,
)
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import ENTROPY_KEY, POLICY_LOSS_KEY, VF_LOSS_KEY
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.annotations import override
from ray.rllib.utils.framework import try_import_torch
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.torch_utils import explained_variance

from rllib_altruism.connectors.columns import (
    ACTED,
    GLOBAL_ADVANTAGES,
    GLOBAL_VALUE_TARGETS,
    LCF_RADIANS,
    MEAN_FIELD_VALUE_TARGETS,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.learner import (
    GLOBAL_VF_LOSS_KEY,
    MEAN_FIELD_VF_LOSS_KEY,
    META_GRADIENT_NORM_KEY,
    META_OBJECTIVE_KEY,
    NeighbourPPOLearner,
)
from rllib_altruism.mixing import (
    ALPHA_SHARED,
    MIN_ADVANTAGE_STD,
    MIX_ALTRUISM,
    MIX_COORDINATED,
    mix_advantages,
)
from rllib_altruism.rl_module import (
    ALPHA_BUFFER,
    LCF_BUFFER,
    VALUE_GLOBAL,
    VALUE_MEAN_FIELD,
    VALUE_OWN,
    lcf_mean_std_from_parameters,
)

torch, nn = try_import_torch()

_HALF_PI = np.pi / 2
# A drawn LCF this close to -1 or 1 (units of pi/2) is taken as clipped (float32 round trip
# through radians); a normal draw lands there with probability ~0.
_CLIPPED_LCF_TOLERANCE = 1e-6
# The learner-state key of the meta step's Adam state (per RLModule id), beside RLlib's own
# ``COMPONENT_OPTIMIZER``: checkpoints and `get_state` carry the moments with the weights.
META_OPTIMIZER_STATE = "meta_optimizer"


class NeighbourPPOTorchLearner(NeighbourPPOLearner, PPOTorchLearner):
    """PPOTorchLearner + mean-field/global value losses + the first-order meta step."""

    @override(PPOTorchLearner)
    def build(self) -> None:
        super().build()
        # Torch's default is a thread per core; a learner of small matrices that takes both
        # cores of a shared machine spins against the other processes (`learner_threads`).
        torch.set_num_threads(learner_threads(self.config))
        self._parameters_before_update: dict[str, list] = {}
        self._meta_optimisers: dict[str, tuple[Any, Any]] = {}

    # ---- state: the meta step's optimiser ----
    @override(PPOTorchLearner)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> dict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        if self._meta_optimisers and self._check_component(
            META_OPTIMIZER_STATE, components, not_components
        ):
            state[META_OPTIMIZER_STATE] = {
                module_id: convert_to_numpy(optimiser.state_dict())
                for module_id, (_, optimiser) in self._meta_optimisers.items()
            }
        return state

    @override(PPOTorchLearner)
    def set_state(self, state: dict) -> None:
        super().set_state(state)
        for module_id, optimiser_state in state.get(META_OPTIMIZER_STATE, {}).items():
            config = self.config.get_config_for_module(module_id)
            module = self.module[module_id].unwrapped()
            self._meta_optimisers.pop(module_id, None)
            _, optimiser = self._meta_optimiser(
                module_id, module, config.advantage_mix, config.meta_lr
            )
            optimiser.load_state_dict(
                tree.map_structure(
                    lambda x: torch.as_tensor(x) if isinstance(x, np.ndarray) else x,
                    optimiser_state,
                )
            )
            for group in optimiser.param_groups:  # the config's rate, not the saved one
                group["lr"] = config.meta_lr

    # ---- loss ----
    @override(PPOTorchLearner)
    def compute_loss_for_module(self, *, module_id, config, batch, fwd_out):
        """PPO's loss (RLlib's arithmetic) with two masks, plus the extra value heads' losses.

        The policy terms (clipped surrogate, entropy bonus, KL penalty) average over the rows
        that acted (`ACTED`); the value terms (PPO's own head and, with the extra heads,
        ``mean_field_vf_loss_coeff * L_MF + global_vf_loss_coeff * L_G``) over all rows of
        the batch. Each value term is a squared error clipped at ``vf_clip_param`` as PPO's.
        All heads read the critic embedding of `forward_train` (one critic pass).
        """
        module = self.module[module_id].unwrapped()
        value_rows = _row_weights(batch, Columns.LOSS_MASK)
        policy_rows = value_rows * _row_weights(batch, ACTED)
        policy_mean, value_mean = _weighted_mean_fn(policy_rows), _weighted_mean_fn(value_rows)

        dist = module.get_train_action_dist_cls().from_logits(fwd_out[Columns.ACTION_DIST_INPUTS])
        ratio = torch.exp(dist.logp(batch[Columns.ACTIONS]) - batch[Columns.ACTION_LOGP])
        advantages = batch[Postprocessing.ADVANTAGES]
        surrogate = torch.min(
            advantages * ratio,
            advantages * torch.clamp(ratio, 1 - config.clip_param, 1 + config.clip_param),
        )
        mean_surrogate = policy_mean(surrogate)
        mean_entropy = policy_mean(dist.entropy())
        entropy_coeff = self.entropy_coeff_schedulers_per_module[module_id].get_current_value()
        total_loss = -mean_surrogate - entropy_coeff * mean_entropy
        mean_kl = torch.zeros((), device=ratio.device)
        if config.use_kl_loss:
            previous = module.get_exploration_action_dist_cls().from_logits(
                batch[Columns.ACTION_DIST_INPUTS]
            )
            mean_kl = policy_mean(previous.kl(dist))
            total_loss = total_loss + self.curr_kl_coeffs_per_module[module_id] * mean_kl

        def squared_error(values, targets):
            error = torch.pow(values - targets, 2.0)
            return error, torch.clamp(error, 0, config.vf_clip_param)

        embeddings = fwd_out.get(Columns.EMBEDDINGS)
        if hasattr(module, "compute_value_streams"):
            streams = module.compute_value_streams(batch, embeddings=embeddings)
        else:
            streams = {VALUE_OWN: module.compute_values(batch, embeddings=embeddings)}
        own_values = streams[VALUE_OWN]
        own_error, own_clipped = squared_error(own_values, batch[Postprocessing.VALUE_TARGETS])
        mean_vf_loss = value_mean(own_clipped)
        total_loss = total_loss + config.vf_loss_coeff * mean_vf_loss
        metrics = {
            POLICY_LOSS_KEY: -mean_surrogate,
            VF_LOSS_KEY: mean_vf_loss,
            LEARNER_RESULTS_VF_LOSS_UNCLIPPED_KEY: value_mean(own_error),
            LEARNER_RESULTS_VF_EXPLAINED_VAR_KEY: explained_variance(
                batch[Postprocessing.VALUE_TARGETS], own_values
            ),
            ENTROPY_KEY: mean_entropy,
            LEARNER_RESULTS_KL_KEY: mean_kl,
        }
        if getattr(module, "has_neighbour_value_heads", False):
            _, mean_field_clipped = squared_error(
                streams[VALUE_MEAN_FIELD], batch[MEAN_FIELD_VALUE_TARGETS]
            )
            _, global_clipped = squared_error(streams[VALUE_GLOBAL], batch[GLOBAL_VALUE_TARGETS])
            metrics[MEAN_FIELD_VF_LOSS_KEY] = value_mean(mean_field_clipped)
            metrics[GLOBAL_VF_LOSS_KEY] = value_mean(global_clipped)
            total_loss = (
                total_loss
                + config.mean_field_vf_loss_coeff * metrics[MEAN_FIELD_VF_LOSS_KEY]
                + config.global_vf_loss_coeff * metrics[GLOBAL_VF_LOSS_KEY]
            )
        self.metrics.log_dict(metrics, key=module_id, window=1)
        return total_loss

    # ---- meta step ----
    @override(NeighbourPPOLearner)
    def _remember_parameters_before_update(self) -> None:
        self._parameters_before_update = {
            module_id: [p.detach().clone() for p in module.parameters()]
            for module_id, module in self.module.items()
        }

    @override(NeighbourPPOLearner)
    def _forget_parameters_before_update(self) -> None:
        self._parameters_before_update = {}

    @override(NeighbourPPOLearner)
    def _meta_step_for_module(self, module_id: str, module: Any, batch: Any) -> None:
        config = self.config.get_config_for_module(module_id)
        batch = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
        valid = _valid_rows(batch)
        # The objective reads the sensitivity of the rows that train the policy only, and a
        # row's sensitivity does not depend on the other rows': its three passes over the
        # network run on those rows (the same values, tested against the whole batch's).
        acting_rows = {k: v[valid] for k, v in batch.items() if v.shape[:1] == valid.shape}
        sensitivity = self.policy_sensitivity_to_global_objective(
            module, acting_rows, self._parameters_before_update[module_id], config.clip_param
        )
        mix = config.advantage_mix

        parameter, optimiser = self._meta_optimiser(module_id, module, mix, config.meta_lr)
        with torch.no_grad():  # the RLModule state may have been set since the last step
            parameter.copy_(self._current_meta_values(module, mix))
        optimiser.zero_grad()
        mixed = _standardised(self._mixed_advantage(mix, parameter, batch), valid)
        objective = (sensitivity * mixed[valid]).mean()
        objective.backward()
        if mix == MIX_ALTRUISM and config.alpha_sharing == ALPHA_SHARED:
            # One alpha for all robots: each takes the robots' mean meta-gradient.
            parameter.grad.copy_(parameter.grad.mean().expand_as(parameter.grad))
        gradient_norm = parameter.grad.norm()
        optimiser.step()
        with torch.no_grad():
            if mix == MIX_ALTRUISM:
                parameter.clamp_(*config.alpha_bounds)
                getattr(module, ALPHA_BUFFER).copy_(parameter)
            else:
                getattr(module, LCF_BUFFER).copy_(parameter)
        self.metrics.log_dict(
            {
                META_GRADIENT_NORM_KEY: gradient_norm.item(),
                META_OBJECTIVE_KEY: objective.item(),
            },
            key=module_id,
            window=1,
        )

    @staticmethod
    def policy_sensitivity_to_global_objective(
        module: Any, batch: dict, parameters_before: list, clip_param: float
    ) -> Any:
        """``s_r = grad J_G(theta_new) . grad log pi_theta_old(a_r|s_r)`` for every row r.

        Args:
            module: The RLModule, holding the parameters after the PPO update.
            batch: The train batch (tensors), with ``GLOBAL_ADVANTAGES``.
            parameters_before: The RLModule's parameters before the update, in
                ``module.parameters()`` order.
            clip_param: PPO's clip parameter, also used in the global surrogate.

        Returns:
            A (B,) tensor, detached.
        """
        parameters = list(module.parameters())
        valid = _valid_rows(batch)

        # grad of the global surrogate at the new parameters (CoPO: the "new policy" loss).
        ratio = torch.exp(module.action_log_probs(batch) - batch[Columns.ACTION_LOGP])
        global_advantages = batch[GLOBAL_ADVANTAGES]
        surrogate = torch.min(
            ratio * global_advantages,
            torch.clamp(ratio, 1 - clip_param, 1 + clip_param) * global_advantages,
        )
        new_gradient = _gradients(surrogate[valid].mean(), parameters)

        # Directional derivative of each row's log-prob at the old parameters along it.
        parameters_after = [p.detach().clone() for p in parameters]
        _copy_into(parameters, parameters_before)
        try:
            row_weights = torch.ones_like(batch[Columns.ACTION_LOGP], requires_grad=True)
            weighted_log_probs = (row_weights * module.action_log_probs(batch)).sum()
            old_gradient = torch.autograd.grad(
                weighted_log_probs, parameters, create_graph=True, allow_unused=True
            )
            projection = sum(
                (g * v).sum()
                for g, v in zip(old_gradient, new_gradient, strict=True)
                if g is not None
            )
            (sensitivity,) = torch.autograd.grad(projection, row_weights)
        finally:
            _copy_into(parameters, parameters_after)
        return sensitivity.detach()

    def _meta_optimiser(self, module_id: str, module: Any, mix: str, lr: float):
        if module_id not in self._meta_optimisers:
            parameter = self._current_meta_values(module, mix).clone().requires_grad_(True)
            optimiser = torch.optim.Adam([parameter], lr=lr, maximize=True)
            self._meta_optimisers[module_id] = (parameter, optimiser)
        return self._meta_optimisers[module_id]

    @staticmethod
    def _current_meta_values(module: Any, mix: str) -> Any:
        if mix == MIX_ALTRUISM:
            return getattr(module, ALPHA_BUFFER).detach()
        if mix == MIX_COORDINATED:
            return getattr(module, LCF_BUFFER).detach()
        raise ValueError(f"no meta step for mix {mix!r}")

    @staticmethod
    def _mixed_advantage(mix: str, parameter: Any, batch: dict) -> Any:
        own, neighbour = batch[OWN_ADVANTAGES], batch[NEIGHBOUR_ADVANTAGES]
        if mix == MIX_ALTRUISM:
            alpha = parameter[batch[ROBOT_INDEX].long()]
            return mix_advantages(mix, own, neighbour, alpha=alpha)
        return mix_advantages(mix, own, neighbour, lcf_rad=_reparameterised_lcf(parameter, batch))


def _reparameterised_lcf(parameter: Any, batch: dict) -> Any:
    """Each row's LCF (radians) as a differentiable function of the LCF distribution.

    A row's phi (units of pi/2) was drawn once for its robot's episode on the sampling side,
    ``phi_r = clip(mean + std * eps_r, -1, 1)``, observed by the policy and mixed into the
    row's advantage (`LCF_RADIANS`). Its noise is recovered under the current distribution,
    ``eps_r = (phi_r - mean) / std``, and held fixed: ``phi_r(mean, std) = mean + std * eps_r``
    equals the drawn value and has the pathwise derivatives d/dmean = 1, d/dstd = eps_r
    (CoPO's reparameterisation, with each row's own draw instead of fresh noise). A draw the
    clip stopped at -1 or 1 does not move with the distribution: its gradient is zero.
    """
    mean, std = lcf_mean_std_from_parameters(parameter)
    drawn = batch[LCF_RADIANS] / _HALF_PI
    noise = (drawn - mean.detach()) / std.detach()
    moving = drawn.abs() < 1.0 - _CLIPPED_LCF_TOLERANCE
    phi = torch.where(moving, mean + std * noise, drawn)
    return phi * _HALF_PI


def learner_threads(config: Any) -> int:
    """Torch threads for a learner: the CPUs it was given (RLlib's "auto" means 1).

    Not the CPUs of its idle EnvRunners too, though PPO samples, then learns, and they wait
    while it updates. Measured side by side, the comparison's iteration with one remote
    EnvRunner (``benchmarks/results/train_throughput_learner_threads.json``, code
    ``cpus_of_the_loop``, reverted): on 2 threads the learning half took 24.6 s per
    iteration against 5.1 s on 1, at a load average of 3-4.6 on this 2-core machine; the
    driver burnt 23.5 s of CPU per iteration against 4.7, torch's OpenMP threads spinning
    at each barrier while the other was descheduled. These machines are shared: one
    thread, unless ``num_cpus_per_learner`` asks for more (and Ray reserves them).
    """
    cpus = config.num_cpus_per_learner
    return max(1, int(cpus)) if isinstance(cpus, (int, float)) else 1


def _standardised(advantages: Any, valid: Any) -> Any:
    """`mixing.standardise` in torch, so the meta gradient flows through its statistics.

    The PPO update used the standardised mix, whose mean and std depend on alpha too: scaling
    alpha's share up also scales the std up, which a gradient of the raw mix ignores (it
    would push every alpha up whatever the task).
    """
    rows = advantages[valid]
    if rows.numel() == 0:
        return advantages
    return (advantages - rows.mean()) / rows.std(correction=0).clamp(min=MIN_ADVANTAGE_STD)


def _valid_rows(batch: dict) -> Any:
    """The rows that train the policy: loss-mask rows that acted (bool, (B,))."""
    return (_row_weights(batch, Columns.LOSS_MASK) * _row_weights(batch, ACTED)).bool()


def _row_weights(batch: dict, key: str) -> Any:
    """The bool column `key` as float weights; all ones when the batch lacks it."""
    if key in batch:
        return batch[key].float()
    rows = next(v for v in batch.values() if isinstance(v, torch.Tensor))
    return torch.ones(len(rows), device=rows.device)


def _weighted_mean_fn(weights: Any):
    """Mean over the rows with weight 1 (0 when there are none)."""
    count = weights.sum().clamp(min=1.0)
    return lambda values: (values * weights).sum() / count


def _gradients(scalar: Any, parameters: list) -> list:
    grads = torch.autograd.grad(scalar, parameters, allow_unused=True)
    return [
        torch.zeros_like(p) if g is None else g.detach()
        for p, g in zip(parameters, grads, strict=True)
    ]


def _copy_into(parameters: list, values: list) -> None:
    with torch.no_grad():
        for parameter, value in zip(parameters, values, strict=True):
            parameter.copy_(value)
