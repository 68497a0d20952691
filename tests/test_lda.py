"""The vectorised LDA peer is scikit-learn's batch LDA, only faster."""
import numpy as np
import pytest
from sklearn.decomposition import LatentDirichletAllocation

from models.lda import LdaConfig, batch_lda, fit_lda


def corpus(seed=1, m=300, v=50, k=4):
    rng = np.random.default_rng(seed)
    topics = rng.dirichlet(np.full(v, 0.1), k)
    docs = np.stack([rng.multinomial(40, t @ topics) for t in rng.dirichlet(np.full(k, 0.3), m)]).astype(float)
    docs[: m // 2] += 0.5 * docs[m // 2:]          # fractional counts, as half-weight neighbours give
    return docs


def test_batch_lda_agrees_with_scikit_learn():
    docs, cfg = corpus(), LdaConfig(num_topics=4, max_iter=8, seed=3, warm_start=False)
    ref = LatentDirichletAllocation(n_components=4, max_iter=8, random_state=3, learning_method="batch")
    theta_ref = ref.fit_transform(docs)
    theta, lam = batch_lda(docs, cfg)
    np.testing.assert_allclose(theta, theta_ref, atol=1e-6)
    np.testing.assert_allclose(lam, ref.components_, rtol=1e-6)


def test_fit_lda_splits_every_observed_word():
    docs = corpus(seed=2)
    theta, topic_word = fit_lda(docs, docs, LdaConfig(num_topics=4, max_iter=5))
    assert theta.shape == (len(docs), 4) and np.allclose(theta.sum(axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(topic_word.sum(axis=0), docs.sum(axis=0), rtol=1e-4)


def test_fit_lda_rejects_an_empty_map():
    with pytest.raises(ValueError, match="at least one cell"):
        fit_lda(np.zeros((0, 5)), np.zeros((0, 5)))


def test_warm_started_passes_fit_nearly_as_well():
    """The faster warm-started option stays a fit of the same quality class (within 5 % likelihood)."""
    docs = corpus(seed=4)

    def log_likelihood(warm):
        theta, lam = batch_lda(docs, LdaConfig(num_topics=4, max_iter=15, seed=0, warm_start=warm))
        return float((docs * np.log(theta @ (lam / lam.sum(axis=1, keepdims=True)))).sum())
    cold, warm = log_likelihood(False), log_likelihood(True)
    assert warm >= cold - 0.05 * abs(cold)


def test_digamma_is_scipys_to_rounding():
    from scipy.special import digamma
    from models.lda import digamma_positive
    x = np.concatenate([np.logspace(-4, 5, 5000), 1 / 16 + np.random.default_rng(0).gamma(0.1, 30, 70000)])
    np.testing.assert_allclose(digamma_positive(x), digamma(x), rtol=1e-8, atol=1e-8)     # float64
    x32 = x.astype(np.float32).reshape(-1, 5)                                            # blocks, 2-D, float32
    got = digamma_positive(x32)
    assert got.dtype == np.float32 and got.shape == x32.shape
    np.testing.assert_allclose(got, digamma(x32.astype(np.float64)), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(digamma_positive(x32.T), got.T)                           # any memory order
    np.testing.assert_allclose(digamma_positive(np.arange(1, 9)), digamma(np.arange(1.0, 9.0)), rtol=1e-8)  # ints
