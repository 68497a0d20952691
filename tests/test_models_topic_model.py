import math

import pytest
import torch

from models.topic_model import (TopicModel, TopicModelConfig, expected_topic_word_counts, gaussian_kl,
                                laplace_prior, topics_used)


def test_laplace_prior_symmetric_and_general():
    mu, var = laplace_prior(torch.ones(10))
    assert torch.allclose(mu, torch.zeros(10)) and torch.allclose(var, torch.full((10,), 0.9))
    mu, var = laplace_prior(torch.full((10,), 0.1))
    assert torch.allclose(var, torch.full((10,), 9.0))
    a = torch.tensor([0.5, 1.0, 2.0])
    mu, var = laplace_prior(a)
    K = 3
    for k in range(K):
        assert math.isclose(mu[k].item(), math.log(a[k]) - torch.log(a).mean().item(), rel_tol=1e-6)
        want = (1 / a[k]) * (1 - 2 / K) + (1 / K ** 2) * (1 / a).sum()
        assert math.isclose(var[k].item(), want.item(), rel_tol=1e-6)


def test_kl_is_zero_at_the_prior_and_positive_elsewhere():
    pm, pv = laplace_prior(torch.ones(4))
    assert torch.allclose(gaussian_kl(pm[None], torch.log(pv)[None], pm, pv), torch.zeros(1), atol=1e-6)
    assert gaussian_kl(pm[None] + 1, torch.log(pv)[None], pm, pv).item() > 0


def test_forward_loss_finite_and_phi_rows_sum_to_one():
    torch.manual_seed(0)
    m = TopicModel(20, TopicModelConfig(num_topics=4, hidden=16))
    x = torch.poisson(torch.rand(32, 20) * 3)
    out = m.loss(x, x * 2)
    assert all(torch.isfinite(v) for v in out.values())
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    phi = m.topic_word()
    assert phi.shape == (4, 20) and torch.allclose(phi.sum(dim=1), torch.ones(4))
    m.eval()
    th = m.theta(x[:1], x[:1])   # a single cell works in eval mode (BatchNorm running statistics)
    assert torch.allclose(th.sum(dim=1), torch.ones(1))


def test_expected_counts_conserve_words_and_topics_used():
    torch.manual_seed(0)
    m = TopicModel(12, TopicModelConfig(num_topics=3, hidden=8)).eval()
    x = torch.poisson(torch.rand(10, 12) * 4)
    th = m.theta(x, x)
    tw = expected_topic_word_counts(m, x, th, chunk=3)
    assert torch.allclose(tw.sum(dim=0), x.sum(dim=0), atol=1e-3)
    assert 1 <= topics_used(th) <= 3 and topics_used(th[:0]) == 0


def test_neighbour_input_can_be_switched_off():
    m = TopicModel(8, TopicModelConfig(num_topics=2, hidden=4, neighbour_input=False))
    assert m.enc[0].in_features == 8
    x = torch.ones(4, 8)
    assert torch.isfinite(m.loss(x, torch.full_like(x, float("nan")))["loss"])
