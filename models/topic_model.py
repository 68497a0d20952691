"""Neural variational topic model (AVITM family, LDA-style decoder) over depth-cell word counts.

Encoder: a cell's word proportions and its cross-neighbours' (square roots, so the input does not depend on how
many words a cell holds) → logistic-normal posterior N(mu, diag σ²) over the softmax basis. Prior: Laplace
approximation of Dirichlet(α). Decoder: p(w | θ) = θ · softmax(B), so topic k's word distribution is
φ_k = softmax(B_k), started near uniform (or at the observed word frequency). Collapse guards (AVITM): batch-norm
without scale on mu and logvar, dropout in the encoder and on θ, Adam with β1 = 0.99 (set in train/).
Map inference is semi-amortised: the encoder's θ starts EM of θ (SQUAREM-accelerated) under the decoder's topics,
on the cell's words plus half its neighbours' (ROST's spatial prior), so a cell's label rests on its evidence.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from models.sparse_em import expected_counts_sparse


@dataclass(frozen=True)
class TopicModelConfig:
    num_topics: int = 16         # K: docs/decisions/num-topics.md
    hidden: int = 100
    dropout: float = 0.2
    alpha: float = 1.0           # symmetric Dirichlet prior concentration
    neighbour_input: bool = True  # use the cross-neighbour counts (encoder input and document: ROST's spatial prior)
    max_doc_words: float = 3000.0  # reconstruction counts scaled down to at most this many words per cell (docs/decisions)
    kl_weight: float = 1.0
    input_norm: str = "hellinger"  # encoder input: sqrt of word proportions (length-invariant), or "log1p" counts
    doc_neighbour_weight: float = 0.5  # a cell's document: its words + this × its neighbours' (also in map inference)
    team_neighbour_weight: float = 0.25  # the same, for the re-inference under the team topics (flow-back): pooled
                                         # topics need less smoothing (docs/decisions/neighbour-weight.md)
    team_label_smoothing: float = 0.2  # Potts weight on the team labels over the cell grid after that re-inference
                                       # (0: θ's argmax; docs/decisions/potts-weight.md)
    background_init: bool = False  # True: every topic starts at the log word frequency of the first cells (+ noise);
                                   # False: near uniform (docs/decisions/decoder-start.md)
    refine_iters: int = 20        # EM steps of θ under the decoder at map time, SQUAREM-accelerated (0: encoder's θ)

    def __post_init__(self):
        if not (self.doc_neighbour_weight >= 0 and self.team_neighbour_weight >= 0):
            raise ValueError(f"model neighbour weights must be >= 0, got doc {self.doc_neighbour_weight}, team "
                             f"{self.team_neighbour_weight}")
        if not self.team_label_smoothing >= 0:
            raise ValueError(f"team_label_smoothing must be >= 0, got {self.team_label_smoothing}")

    @property
    def document_weight(self) -> float:
        """Weight of the neighbours' words in a cell's document (0 when neighbours are not used)."""
        return float(self.doc_neighbour_weight) if self.neighbour_input else 0.0

    @property
    def team_document_weight(self) -> float:
        """Weight of the neighbours' words in a cell's document when it is re-inferred under team topics."""
        return float(self.team_neighbour_weight) if self.neighbour_input else 0.0


def laplace_prior(alpha: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance of the diagonal Laplace approximation of Dirichlet(alpha) in the softmax basis."""
    K = alpha.shape[0]
    log_a = torch.log(alpha)
    mu = log_a - log_a.mean()
    var = (1.0 / alpha) * (1.0 - 2.0 / K) + (1.0 / alpha).sum() / (K * K)
    return mu, var


def gaussian_kl(mu: torch.Tensor, logvar: torch.Tensor, prior_mu: torch.Tensor, prior_var: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, e^logvar) ‖ N(prior_mu, prior_var)) per row, summed over the K dimensions."""
    var = torch.exp(logvar)
    return 0.5 * ((var / prior_var) + (prior_mu - mu) ** 2 / prior_var - 1.0
                  + torch.log(prior_var) - logvar).sum(dim=1)


def encoder_input(counts: torch.Tensor, neighbour_counts: torch.Tensor, use_neighbours: bool,
                  norm: str = "log1p") -> torch.Tensor:
    """Square roots of the word proportions (a unit vector whatever the word total), or log1p of the counts."""
    if norm != "hellinger":
        return torch.log1p(torch.cat([counts, neighbour_counts], dim=1) if use_neighbours else counts)
    own = torch.sqrt(counts / counts.sum(dim=1, keepdim=True).clamp_min(1e-6))
    if not use_neighbours:
        return own
    nb = torch.sqrt(neighbour_counts / neighbour_counts.sum(dim=1, keepdim=True).clamp_min(1e-6))
    return torch.cat([own, nb], dim=1)


class TopicModel(nn.Module):
    def __init__(self, vocab_size: int, cfg: TopicModelConfig = TopicModelConfig()):
        super().__init__()
        self.cfg, self.V, self.K = cfg, vocab_size, cfg.num_topics
        d_in = vocab_size * (2 if cfg.neighbour_input else 1)
        self.enc = nn.Sequential(nn.Linear(d_in, cfg.hidden), nn.Softplus(),
                                 nn.Linear(cfg.hidden, cfg.hidden), nn.Softplus(), nn.Dropout(cfg.dropout))
        self.mu = nn.Linear(cfg.hidden, self.K)
        self.logvar = nn.Linear(cfg.hidden, self.K)
        self.bn_mu = nn.BatchNorm1d(self.K, affine=False)
        self.bn_lv = nn.BatchNorm1d(self.K, affine=False)
        self.theta_drop = nn.Dropout(cfg.dropout)
        self.B = nn.Parameter(torch.randn(self.K, vocab_size) * math.sqrt(2.0 / (self.K + vocab_size)))
        pm, pv = laplace_prior(torch.full((self.K,), float(cfg.alpha)))
        self.register_buffer("prior_mu", pm)
        self.register_buffer("prior_var", pv)
        self.register_buffer("decoder_ready", torch.tensor(not cfg.background_init))

    @torch.no_grad()
    def init_decoder(self, counts: torch.Tensor) -> None:
        """With `background_init`: topics start at the observed word frequency plus noise, not near uniform (which
        keeps e.g. 92 % of their mass on visual words where cells hold one third for thousands of Adam steps). Not
        the default: with the SQUAREM map θ the uniform start maps better on the training worlds
        (docs/decisions/decoder-start.md)."""
        freq = counts.sum(dim=0) + 0.5
        self.B.copy_(torch.log(freq / freq.sum())[None, :] + 0.5 * torch.randn_like(self.B))
        self.decoder_ready.fill_(True)

    def encode(self, counts: torch.Tensor, neighbour_counts: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        h = self.enc(encoder_input(counts, neighbour_counts, self.cfg.neighbour_input, self.cfg.input_norm))
        return self.bn_mu(self.mu(h)), self.bn_lv(self.logvar(h))

    def topic_word(self) -> torch.Tensor:
        """φ (K, V): each row a word distribution (rows sum to 1)."""
        return torch.softmax(self.B, dim=1)

    def theta(self, counts: torch.Tensor, neighbour_counts: torch.Tensor) -> torch.Tensor:
        """Posterior-mean-logit topic distribution (M, K) of the encoder (deterministic)."""
        mu, _ = self.encode(counts, neighbour_counts)
        return torch.softmax(mu, dim=1)

    def document(self, counts: torch.Tensor, neighbour_counts: torch.Tensor) -> torch.Tensor:
        w = self.cfg.document_weight
        return counts + w * neighbour_counts if w else counts

    def map_theta(self, counts: torch.Tensor, neighbour_counts: torch.Tensor) -> torch.Tensor:
        """θ (M, K) of mapped cells: the encoder's θ refined by EM under the decoder's topics."""
        return refine_theta(self.topic_word(), self.document(counts, neighbour_counts),
                            self.theta(counts, neighbour_counts), self.cfg.refine_iters)

    def loss(self, counts: torch.Tensor, neighbour_counts: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Negative ELBO per cell (averaged): reconstruction of the cell's own words + KL to the prior."""
        mu, logvar = self.encode(counts, neighbour_counts)
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        theta = torch.softmax(z, dim=1)
        if self.training and self.cfg.dropout > 0:  # dropout on θ, renormalised so p(w|θ) stays a distribution
            theta = self.theta_drop(theta)
            theta = theta / theta.sum(dim=1, keepdim=True).clamp_min(1e-8)
        p_w = theta @ self.topic_word()
        x = self.document(counts, neighbour_counts)
        n = x.sum(dim=1, keepdim=True)
        x = x * torch.clamp(self.cfg.max_doc_words / n.clamp_min(1.0), max=1.0)
        rec = -(x * torch.log(p_w + 1e-10)).sum(dim=1)
        kl = gaussian_kl(mu, logvar, self.prior_mu, self.prior_var)
        loss = (rec + self.cfg.kl_weight * kl).mean()
        return {"loss": loss, "rec": rec.mean(), "kl": kl.mean()}


def em_step(phi: torch.Tensor, docs: torch.Tensor, theta: torch.Tensor, has_words: torch.Tensor) -> torch.Tensor:
    """One EM step of each document's topic proportions with the topics φ fixed (LDA's E-step with a flat prior):
    θ_k ← θ_k Σ_w x_w φ_kw / p(w | θ), renormalised; rows without words keep their θ."""
    p_w = (theta @ phi).clamp_min(1e-12)
    new = theta * ((docs / p_w) @ phi.t())
    return torch.where(has_words, new / new.sum(dim=1, keepdim=True).clamp_min(1e-12), theta)


def squarem_point(theta: torch.Tensor, t1: torch.Tensor, t2: torch.Tensor, max_step: float = 3.0) -> torch.Tensor:
    """SQUAREM's extrapolation (Varadhan & Roland 2008, scheme S3) from θ along two EM steps θ → t1 → t2, per row,
    in log θ (so the point stays on the simplex without clipping), its step length α bounded to [−max_step, −1]
    (α = −1 is t2 itself). Unbounded, or clipped in θ, it overshot (scratch, planted mixtures: after 20 or even 99
    steps some cells were behind plain EM's same number of steps); the bound 3 was chosen by the fused map on the
    training worlds (docs/decisions/map-theta.md)."""
    l0, l1, l2 = theta.clamp_min(1e-30).log(), t1.clamp_min(1e-30).log(), t2.clamp_min(1e-30).log()
    r, v = l1 - l0, l2 - 2 * l1 + l0
    norm_r = torch.linalg.vector_norm(r, dim=1, keepdim=True)
    alpha = (-norm_r / torch.linalg.vector_norm(v, dim=1, keepdim=True).clamp_min(1e-12)).clamp(-max_step, -1.0)
    return torch.softmax(l0 - 2 * alpha * r + alpha * alpha * v, dim=1)


def refine_theta(phi: torch.Tensor, docs: torch.Tensor, theta: torch.Tensor, iters: int) -> torch.Tensor:
    """Each document's maximum-likelihood θ under the topics φ, from `theta`, in `iters` EM steps accelerated by
    SQUAREM: cycles of two steps, an extrapolation along them and one step from there, then plain steps for what
    is left. Plain EM creeps to its fixed point, and 20 plain steps stop short of it by how many words a cell
    holds (the viewing leak: docs/decisions/map-theta.md); 20 accelerated steps get as far as 40–100 plain ones, for the same cost."""
    has_words = docs.sum(dim=1, keepdim=True) > 0
    done = 0
    while done + 3 <= iters:
        t1 = em_step(phi, docs, theta, has_words)
        t2 = em_step(phi, docs, t1, has_words)
        theta = em_step(phi, docs, torch.where(has_words, squarem_point(theta, t1, t2), theta), has_words)
        done += 3
    for _ in range(iters - done):
        theta = em_step(phi, docs, theta, has_words)
    return theta


def expected_topic_word_counts(model: TopicModel, counts, theta: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """K×V expected word counts: each observed word split over topics by its posterior responsibility.
    `counts`: a dense (M, V) tensor, or a scipy CSR (a robot's sparse map; only stored words are visited)."""
    phi = model.topic_word()
    if sp.issparse(counts):   # host arithmetic (scipy): φ and θ come to the CPU, the result stays there
        return torch.from_numpy(expected_counts_sparse(phi.detach().cpu().numpy().astype(np.float64), counts,
                                                       theta.cpu().numpy()).astype(np.float32))
    out = torch.zeros_like(phi)
    for s in range(0, counts.shape[0], chunk):
        x, th = counts[s: s + chunk].to(phi.device), theta[s: s + chunk].to(phi.device)
        p_w = (th @ phi).clamp_min(1e-12)                 # (m, V)
        out += phi * (th.t() @ (x / p_w))                 # Σ_c θ_ck φ_kv x_cv / p_cv
    return out


def topics_used(theta: torch.Tensor) -> int:
    """Number of topics that are the most likely topic of at least one cell."""
    if theta.shape[0] == 0:
        return 0
    return int(torch.unique(theta.argmax(dim=1)).numel())
