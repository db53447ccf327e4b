"""The advantage-mixing analysis (benchmarks/advantage_mixing.py) on small made-up batches
whose answers are known: a linear Gaussian policy whose gradients numpy can write down."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing
from test_readme_figures import _benchmark

from rllib_altruism.connectors.columns import (
    ACTED,
    GLOBAL_ADVANTAGES,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.mixing import standardise

ROWS, ROBOTS, OBS = 40, 4, 3


@pytest.fixture(scope="module")
def analysis():
    return _benchmark("advantage_mixing")


class LinearGaussianPolicy(torch.nn.Module):
    """log pi(a|s) = log N(a; W s, 1): grad_W of mean(A * log pi) is mean(A * (a - W s) s^T)."""

    def __init__(self, alpha):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.randn(1, OBS, dtype=torch.float64))
        self.alpha = np.asarray(alpha, dtype=np.float64)

    def get_alpha(self):
        return self.alpha

    def action_log_probs(self, batch):
        mean = batch[Columns.OBS] @ self.weight.T
        return torch.distributions.Normal(mean, 1.0).log_prob(batch[Columns.ACTIONS]).sum(-1)


def made_up_batch(rng, own, neighbour, alpha, global_, acted=None):
    robots = np.arange(ROWS) % ROBOTS
    acted = np.ones(ROWS, dtype=bool) if acted is None else acted
    mixed = own + np.asarray(alpha)[robots] * neighbour
    return {
        Columns.OBS: torch.as_tensor(rng.normal(size=(ROWS, OBS))),
        Columns.ACTIONS: torch.as_tensor(rng.normal(size=(ROWS, 1))),
        Columns.LOSS_MASK: torch.ones(ROWS, dtype=torch.bool),
        ACTED: torch.as_tensor(acted),
        ROBOT_INDEX: torch.as_tensor(robots),
        OWN_ADVANTAGES: torch.as_tensor(own),
        NEIGHBOUR_ADVANTAGES: torch.as_tensor(neighbour),
        Postprocessing.ADVANTAGES: torch.as_tensor(standardise(mixed, acted)),
        GLOBAL_ADVANTAGES: torch.as_tensor(standardise(global_, acted)),
    }


def numpy_gradient(policy, batch, advantages, rows):
    s = batch[Columns.OBS].numpy()[rows]
    a = batch[Columns.ACTIONS].numpy()[rows, 0]
    w = policy.weight.detach().numpy()[0]
    return np.mean(advantages[:, None] * (a - s @ w)[:, None] * s, axis=0)


def numpy_cosine(x, y):
    return float(x @ y / np.linalg.norm(x) / np.linalg.norm(y))


def test_without_altruism_the_mix_is_the_own_advantage(analysis):
    rng = np.random.default_rng(0)
    own, neighbour, global_ = rng.normal(size=(3, ROWS))
    alpha = np.zeros(ROBOTS)
    figures = analysis.mixing_figures(
        LinearGaussianPolicy(alpha), made_up_batch(rng, own, neighbour, alpha, global_)
    )
    assert figures["neighbour_share"] == 0.0
    assert figures["corr_own_mixed"] == pytest.approx(1.0)
    assert figures["sign_agreement"] == 1.0
    assert figures["cos_own_mixed"] == pytest.approx(1.0)
    assert figures["cos_gain_toward_global"] == pytest.approx(0.0, abs=1e-12)


def test_the_figures_match_plain_numpy_on_the_rows_that_acted(analysis):
    rng = np.random.default_rng(1)
    own, neighbour, global_ = rng.normal(size=(3, ROWS))
    alpha = np.array([0.5, -0.3, 0.9, 0.1])
    acted = rng.random(ROWS) < 0.7
    policy = LinearGaussianPolicy(alpha)
    batch = made_up_batch(rng, own, neighbour, alpha, global_, acted)
    figures = analysis.mixing_figures(policy, batch)

    robots = np.arange(ROWS)[acted] % ROBOTS
    o, n = own[acted], neighbour[acted]
    mixed = o + alpha[robots] * n
    assert figures["acted_rows"] == acted.sum()
    assert figures["corr_own_neighbour"] == pytest.approx(np.corrcoef(o, n)[0, 1])
    assert figures["neighbour_share"] == pytest.approx(np.std(alpha[robots] * n) / np.std(o))
    assert figures["corr_own_mixed"] == pytest.approx(np.corrcoef(o, mixed)[0, 1])
    assert figures["sign_agreement"] == pytest.approx(np.mean(np.sign(o) == np.sign(mixed)))

    g_own = numpy_gradient(policy, batch, standardise(o), acted)
    g_mixed = numpy_gradient(policy, batch, standardise(mixed), acted)
    g_global = numpy_gradient(policy, batch, standardise(global_, acted)[acted], acted)
    assert figures["cos_own_mixed"] == pytest.approx(numpy_cosine(g_own, g_mixed))
    assert figures["cos_own_global"] == pytest.approx(numpy_cosine(g_own, g_global))
    assert figures["cos_mixed_global"] == pytest.approx(numpy_cosine(g_mixed, g_global))


def test_a_neighbour_stream_equal_to_the_own_one_scales_it(analysis):
    rng = np.random.default_rng(2)
    own, global_ = rng.normal(size=(2, ROWS))
    alpha = np.full(ROBOTS, 0.5)
    figures = analysis.mixing_figures(
        LinearGaussianPolicy(alpha), made_up_batch(rng, own, own.copy(), alpha, global_)
    )
    assert figures["corr_own_neighbour"] == pytest.approx(1.0)
    assert figures["neighbour_share"] == pytest.approx(0.5)
    # 1.5 * A_own standardises to the same advantage: the same update direction
    assert figures["cos_own_mixed"] == pytest.approx(1.0)
