"""How the four algorithms mix a robot's own and its neighbours' advantages.

This is the one place where IPPO, MFPPO, CoPO and AltruismPPO differ in the policy loss:

| mix            | algorithms     | advantage used by the PPO surrogate                  |
|----------------|----------------|------------------------------------------------------|
| ``own``        | IPPO, MFPPO    | ``A_i``                                              |
| ``altruism``   | AltruismPPO    | ``A_i + alpha_i * A_MF`` (paper eq. (3))             |
| ``coordinated``| CoPO           | ``cos(phi) * A_i + sin(phi) * A_nb`` (Peng et al.)   |

All inputs are *raw* (unstandardised) GAE advantages. GAE is linear in the reward when each
reward stream has its own value head, so ``A_i + alpha_i * A_MF`` is exactly the GAE advantage of
the altruism reward of eq. (2), ``R_i + alpha_i * R_MF``, with the value ``V_i + alpha_i * V_MF``.
That equivalence only holds before standardisation; hence the order of operations here is:
mix the raw advantages first, then standardise the mix once (:func:`standardise`), as PPO
standardises its advantage. Standardising each stream before mixing would silently rescale
``alpha`` by the ratio of the two streams' spreads.

The functions accept numpy arrays or torch tensors (the meta-gradient steps differentiate the
mix with respect to ``alpha`` / ``phi`` in torch).
"""

from __future__ import annotations

from typing import Any

import numpy as np

MIX_OWN = "own"
MIX_ALTRUISM = "altruism"
MIX_COORDINATED = "coordinated"
MIXES = (MIX_OWN, MIX_ALTRUISM, MIX_COORDINATED)
# AltruismPPO's `alpha_sharing` (the learner's meta step reads it): one alpha per robot, each
# meta-learned on its own (the paper's), or one alpha common to all robots, meta-learned on the
# robots' mean meta-gradient (an ablation).
ALPHA_PERSONAL = "personal"
ALPHA_SHARED = "shared"
ALPHA_SHARINGS = (ALPHA_PERSONAL, ALPHA_SHARED)

# PPO's own floor on the advantage spread (ray/rllib/connectors/learner/
# general_advantage_estimation.py): a batch of identical advantages is centred, not blown up.
MIN_ADVANTAGE_STD = 1e-4


def _math_lib(x: Any):
    """numpy or torch, whichever `x` belongs to (torch only imported when used)."""
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np
    import torch

    return torch


def uses_neighbour_advantage(mix: str) -> bool:
    """Whether `mix` needs the neighbour (mean-field) advantage stream at all."""
    _check_mix(mix)
    return mix != MIX_OWN


def mix_advantages(
    mix: str,
    own: Any,
    neighbour: Any = None,
    *,
    alpha: Any = None,
    lcf_rad: Any = None,
) -> Any:
    """Returns the advantage per row that the PPO surrogate uses.

    Args:
        mix: One of ``MIXES``.
        own: Raw GAE advantage of each row's own reward, shape (B,).
        neighbour: Raw GAE advantage of each row's neighbour signal (mean-field reward), shape
            (B,). Ignored for ``own``.
        alpha: Altruism factor of each row's module, shape (B,) (``altruism`` only).
        lcf_rad: Local coordination factor of each row in radians, shape (B,) or scalar
            (``coordinated`` only).

    Returns:
        The mixed raw advantage, shape (B,), same array type as `own`.
    """
    _check_mix(mix)
    if mix == MIX_OWN:
        return own
    if neighbour is None:
        raise ValueError(f"mix {mix!r} needs the neighbour advantage, got None")
    if mix == MIX_ALTRUISM:
        if alpha is None:
            raise ValueError("mix 'altruism' needs alpha per row, got None")
        return own + alpha * neighbour
    if lcf_rad is None:
        raise ValueError("mix 'coordinated' needs lcf_rad per row, got None")
    lib = _math_lib(own)
    return lib.cos(lcf_rad) * own + lib.sin(lcf_rad) * neighbour


def standardise(advantages: np.ndarray, valid_mask: np.ndarray | None = None) -> np.ndarray:
    """Centres and scales advantages as PPO does, with statistics over the valid rows only.

    RLlib's GAE piece takes mean and std over every row, including the one artificial bootstrap
    row per episode chunk that `AddOneTsToEpisodesAndTruncate` appends (masked out of the loss).
    Those rows carry no real advantage, so here they are left out of the statistics (and are
    still transformed, they are masked anyway). Otherwise the same formula:
    ``(A - mean) / max(MIN_ADVANTAGE_STD, std)``.

    Args:
        advantages: Raw advantages, shape (B,).
        valid_mask: Boolean mask of the rows that enter the loss, shape (B,); None = all rows.
    """
    valid = advantages if valid_mask is None else advantages[valid_mask]
    if valid.size == 0:
        return advantages
    return (advantages - valid.mean()) / max(MIN_ADVANTAGE_STD, float(valid.std()))


def _check_mix(mix: str) -> None:
    if mix not in MIXES:
        raise ValueError(f"unknown advantage mix {mix!r}; expected one of {MIXES}")
