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


def test_neighbour_weights_of_documents_are_checked_and_off_without_neighbours():
    cfg = TopicModelConfig()
    assert (cfg.document_weight, cfg.team_document_weight) == (0.5, 0.25)
    assert TopicModelConfig(neighbour_input=False).team_document_weight == 0.0
    with pytest.raises(ValueError, match="neighbour weights"):
        TopicModelConfig(team_neighbour_weight=-0.1)


def test_encoder_input_does_not_depend_on_how_many_words_a_cell_holds():
    from models.topic_model import encoder_input
    x = torch.poisson(torch.rand(5, 12) * 3) + 1
    a = encoder_input(x, 2 * x, True, "hellinger")
    b = encoder_input(10 * x, 7 * x, True, "hellinger")
    assert torch.allclose(a, b, atol=1e-6)
    assert torch.allclose((a[:, :12] ** 2).sum(1), torch.ones(5), atol=1e-5)   # unit vectors


def test_em_refinement_recovers_planted_topic_mixtures():
    from models.topic_model import refine_theta
    g = torch.Generator().manual_seed(0)
    phi = torch.distributions.Dirichlet(torch.full((30,), 0.1)).sample((3,))
    truth = torch.tensor([[1.0, 0, 0], [0, 0.5, 0.5], [0.2, 0, 0.8]])
    docs = torch.stack([torch.multinomial(t @ phi, 4000, replacement=True, generator=g).bincount(minlength=30)
                        for t in truth]).double()
    start = torch.full((3, 3), 1 / 3, dtype=torch.float64)
    est = refine_theta(phi.double(), docs, start, 200)
    assert torch.allclose(est, truth.double(), atol=0.05)
    empty = refine_theta(phi.double(), torch.zeros(1, 30, dtype=torch.float64), start[:1], 5)
    assert torch.allclose(empty, start[:1])   # a cell with no words keeps its start


def test_accelerated_em_gets_further_than_plain_em_and_never_behind_it():
    """20 SQUAREM-accelerated steps get further towards the maximum likelihood than 40 plain EM steps, and no
    cell ends behind 20 plain steps (the unbounded or θ-clipped extrapolation left some far behind), on cells of
    few and many words under K = 16 overlapping topics (the map θ's regime)."""
    from models.topic_model import em_step, refine_theta
    g = torch.Generator().manual_seed(1)
    K, V, M = 16, 200, 400
    phi = torch.distributions.Dirichlet(torch.full((V,), 0.3)).sample((K,)).double()
    truth = torch.distributions.Dirichlet(torch.full((K,), 0.3)).sample((M,)).double()
    n = torch.randint(10, 400, (M,), generator=g)
    docs = torch.stack([torch.multinomial(t @ phi, int(k), replacement=True, generator=g).bincount(minlength=V)
                        for t, k in zip(truth, n)]).double()
    docs[0] = 0
    start = torch.full((M, K), 1 / K, dtype=torch.float64)

    def loglik(th):   # per cell
        return (docs * torch.log(th @ phi)).sum(1)

    def plain(steps):
        th, has = start, docs.sum(1, keepdim=True) > 0
        for _ in range(steps):
            th = em_step(phi, docs, th, has)
        return th

    fast = refine_theta(phi, docs, start, 20)
    assert float(loglik(plain(20)).sum()) < float(loglik(plain(40)).sum()) < float(loglik(fast).sum())
    assert bool((loglik(fast) >= loglik(plain(20)) - 1e-9).all())
    assert torch.allclose(fast.sum(1), torch.ones(M, dtype=torch.float64)) and bool((fast >= 0).all())
    assert torch.equal(fast[0], start[0])                       # no words: keeps its start
    assert torch.equal(refine_theta(phi, docs, start, 0), start)


def test_decoder_starts_at_the_observed_word_frequency():
    torch.manual_seed(0)
    m = TopicModel(6, TopicModelConfig(num_topics=50, hidden=4, background_init=True))
    assert not bool(m.decoder_ready)
    counts = torch.tensor([[6.0, 3, 1, 0, 0, 0], [6.0, 3, 1, 0, 0, 0]])
    m.init_decoder(counts)
    assert bool(m.decoder_ready)
    mean_phi = m.topic_word().mean(0)
    assert mean_phi[0] > mean_phi[1] > mean_phi[2] > mean_phi[3]


def test_online_model_recovers_planted_topics():
    """Cells drawn from 3 planted word distributions: after online training the map's labels are those classes."""
    import numpy as np
    from sklearn.metrics import adjusted_mutual_info_score
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    V = 24
    phi = rng.dirichlet(np.full(V, 0.1), size=3)
    cls = rng.integers(0, 3, 600)
    X = torch.from_numpy(np.stack([rng.multinomial(int(rng.integers(20, 400)), phi[c]) for c in cls]).astype(np.float32))
    m = TopicModel(V, TopicModelConfig(num_topics=6, hidden=32, neighbour_input=False))
    opt = torch.optim.Adam(m.parameters(), lr=6e-3, betas=(0.99, 0.999))
    m.init_decoder(X)
    for step in range(400):
        b = X[torch.randint(0, len(X), (64,))]
        loss = m.loss(b, b)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    with torch.no_grad():
        labels = m.map_theta(X, X).argmax(1).numpy()
    assert adjusted_mutual_info_score(cls, labels) > 0.8
