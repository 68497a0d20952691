"""CLEAR (Fathian et al., T-RO 2020): consistent multi-view matching from a noisy pairwise association graph.

Each step of the paper's algorithm is one function below; `match` chains them. The dense path works on
torch tensors on any device; inputs from a few thousand items up go through `clear.sparse`, which builds the
same Laplacian as a scipy sparse matrix and computes only the eigenpairs the later steps use.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components

from .matching import (Matching, as_dense_affinity, check_positive, check_shape, check_view_sizes,
                       is_sparse_input, matching_from_labels, resolve_device, resolve_dtype, view_index)

SPARSE_MIN_ITEMS = 2000      # method="auto" switches to the sparse path from this many items on
PIVOT_GRAM_MAX_ITEMS = 4096  # below this, pivot search precomputes |U Uᵀ| (n² memory) instead of n matvecs
ASSIGNMENTS = ("greedy", "hungarian")
METHODS = ("auto", "dense", "sparse")


@dataclass
class EigenBlocks:
    """Eigenpairs of equally sized connected components, batched: B components of s nodes, k pairs each."""
    nodes: torch.Tensor    # (B, s) item indices
    values: torch.Tensor   # (B, k) eigenvalues, ascending
    vectors: torch.Tensor  # (B, s, k)


# --- step 1 -------------------------------------------------------------------------------------------
def symmetrise_and_force_distinct(affinity: torch.Tensor, view_sizes, distinct: bool = True) -> torch.Tensor:
    """P = (A + Aᵀ)/2; with `distinct`, each view's own block becomes the identity (no two items of one view
    can be the same object, and an item is itself)."""
    p = (affinity + affinity.T) / 2
    if distinct:
        vid = view_index(view_sizes, device=p.device)
        same_view = vid[:, None] == vid[None, :]
        eye = torch.eye(p.shape[0], dtype=p.dtype, device=p.device)
        p = torch.where(same_view, eye, p)
    return p


# --- step 2 -------------------------------------------------------------------------------------------
def build_laplacian(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Adjacency A = P without its diagonal, degree D = row sums of A, Laplacian L = D − A."""
    adjacency = p - torch.diag(torch.diagonal(p))
    degree = adjacency.sum(dim=1)
    laplacian = torch.diag(degree) - adjacency
    return laplacian, adjacency, degree


# --- step 3 -------------------------------------------------------------------------------------------
def normalise_laplacian(laplacian: torch.Tensor, degree: torch.Tensor) -> torch.Tensor:
    """L_nrm = (D+I)^-½ L (D+I)^-½ — the +I keeps isolated items (degree 0) finite."""
    scale = (degree + 1).rsqrt()
    return laplacian * scale[:, None] * scale[None, :]


# --- step 4 -------------------------------------------------------------------------------------------
def component_labels(adjacency_pattern) -> np.ndarray:
    """Connected component of every item (scipy, on the CPU: only the nonzero pattern travels)."""
    _, labels = connected_components(adjacency_pattern, directed=False)
    return labels


def group_components(labels: np.ndarray) -> list[np.ndarray]:
    """Components grouped by size: one (B, s) array of item indices per distinct size s."""
    order = np.argsort(labels, kind="stable")
    counts = np.bincount(labels)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    groups = []
    for s in np.unique(counts):
        comps = np.flatnonzero(counts == s)
        groups.append(order[starts[comps][:, None] + np.arange(s)[None, :]])
    return groups


def batched_eigh(blocks: torch.Tensor, nodes: torch.Tensor, keep: int | None = None) -> EigenBlocks:
    """torch.linalg.eigh of a (B, s, s) stack of symmetric blocks; keep the `keep` smallest pairs."""
    values, vectors = torch.linalg.eigh(blocks)
    if keep is not None and keep < values.shape[1]:
        values, vectors = values[:, :keep], vectors[:, :, :keep]
    return EigenBlocks(nodes=nodes, values=values, vectors=vectors)


def block_eigendecomposition(lap_nrm: torch.Tensor, adjacency: torch.Tensor) -> list[EigenBlocks]:
    """Eigen-decompose L_nrm one connected component at a time (it is block diagonal under that ordering),
    batching equally sized components into one eigh call."""
    pattern = (adjacency != 0).cpu().numpy()
    out = []
    for group in group_components(component_labels(pattern)):
        idx = torch.as_tensor(group, device=lap_nrm.device)
        out.append(batched_eigh(lap_nrm[idx[:, :, None], idx[:, None, :]], idx))
    return out


# --- step 5 -------------------------------------------------------------------------------------------
def estimate_universe_size(eigenvalues: torch.Tensor, view_sizes, eig_threshold: float = 0.5,
                           distinct: bool = True) -> int:
    """m = number of eigenvalues of L_nrm below the threshold; with `distinct`, at least the largest view
    (every item of a view needs its own object)."""
    m = int((eigenvalues < eig_threshold).sum())
    if distinct:
        m = max(m, max(view_sizes))
    return min(max(m, 1), eigenvalues.numel())


# --- step 6 -------------------------------------------------------------------------------------------
def smallest_eigenvectors(blocks: list[EigenBlocks], n: int, m: int) -> torch.Tensor:
    """n×m matrix of the m eigenvectors with smallest eigenvalues, scattered back to item order."""
    values = torch.cat([b.values.reshape(-1) for b in blocks])
    order = torch.sort(values, stable=True).indices[:m]
    ref = blocks[0].vectors
    u0 = torch.zeros(n, m, dtype=ref.dtype, device=ref.device)
    offset = 0
    for blk in blocks:
        bsz, k = blk.values.shape
        cols = torch.nonzero((order >= offset) & (order < offset + bsz * k)).reshape(-1)
        b, j = (order[cols] - offset) // k, (order[cols] - offset) % k
        # column c of U0 is eigenvector j of component b, placed on that component's items
        u0[blk.nodes[b], cols[:, None]] = blk.vectors[b, :, j]
        offset += bsz * k
    return u0


def embed(u0: torch.Tensor) -> torch.Tensor:
    """Row-normalise the spectral embedding (a row with no mass in the kept subspace stays zero)."""
    norms = torch.linalg.vector_norm(u0, dim=1, keepdim=True)
    return u0 / norms.clamp_min(torch.finfo(u0.dtype).tiny)


# --- step 7 -------------------------------------------------------------------------------------------
def pick_pivots(u: torch.Tensor, m: int) -> torch.Tensor:
    """Cluster centres: row 0 first, then repeatedly the row least aligned (smallest summed |⟨u_i, u_p⟩|)
    with the pivots chosen so far. Returns the m pivot row indices."""
    n = u.shape[0]
    gram = (u @ u.T).abs() if n <= PIVOT_GRAM_MAX_ITEMS else None
    pivots = torch.zeros(m, dtype=torch.long, device=u.device)
    taken = torch.zeros(n, dtype=torch.bool, device=u.device)
    taken[0] = True
    score = torch.zeros(n, dtype=u.dtype, device=u.device)
    inf = torch.tensor(float("inf"), dtype=u.dtype, device=u.device)
    last = pivots[0]
    for k in range(1, m):  # indices stay tensors so a GPU run does not synchronise every step
        score += gram[:, last] if gram is not None else (u @ u[last]).abs()
        last = torch.argmin(torch.where(taken, inf, score))
        pivots[k] = last
        taken[last] = True
    return pivots


# --- step 8 -------------------------------------------------------------------------------------------
def pivot_costs(u: torch.Tensor, pivots: torch.Tensor) -> torch.Tensor:
    """F = 1 − U Cᵀ with C the pivot rows."""
    return 1 - u @ u[pivots].T


def greedy_assign(cost: torch.Tensor, view_sizes) -> torch.Tensor:
    """Per view, distinct columns by the reference's greedy rule: each unassigned row bids for its cheapest
    free column, the cheapest bid (then the lowest row) wins a contested column, repeat. All views at once."""
    n, m = cost.shape
    dev, vid = cost.device, view_index(view_sizes, device=cost.device)
    nv, kmax = len(view_sizes), max(view_sizes)
    starts = torch.cumsum(torch.as_tensor((0,) + tuple(view_sizes[:-1]), device=dev), 0)
    pos = torch.arange(n, device=dev) - starts[vid]
    inf = torch.tensor(float("inf"), dtype=cost.dtype, device=dev)
    padded = torch.full((nv, kmax, m), float("inf"), dtype=cost.dtype, device=dev)
    padded[vid, pos] = cost
    active = torch.zeros(nv, kmax, dtype=torch.bool, device=dev)
    active[vid, pos] = True
    free = torch.ones(nv, m, dtype=torch.bool, device=dev)
    labels = torch.full((nv, kmax), -1, dtype=torch.long, device=dev)
    rows = torch.arange(kmax, device=dev).expand(nv, kmax)
    for _ in range(kmax):  # every round assigns at least one row per view that still has some
        bid, col = torch.where(free[:, None, :], padded, inf).min(dim=2)
        bid = torch.where(active, bid, inf)
        best = torch.full((nv, m), float("inf"), dtype=cost.dtype, device=dev).scatter_reduce(
            1, col, bid, reduce="amin")
        cheapest = active & (bid == best.gather(1, col))
        first = torch.full((nv, m), kmax, dtype=torch.long, device=dev).scatter_reduce(
            1, col, torch.where(cheapest, rows, kmax), reduce="amin")
        win = cheapest & (rows == first.gather(1, col))
        labels[win] = col[win]
        active &= ~win
        wv, wr = torch.nonzero(win, as_tuple=True)
        free[wv, col[wv, wr]] = False
        if not bool(active.any()):
            break
    return labels[vid, pos]


def hungarian_assign(cost: torch.Tensor, view_sizes) -> torch.Tensor:
    """Per view, the optimal distinct assignment (scipy linear_sum_assignment, on the CPU)."""
    f = cost.detach().cpu().numpy()
    labels = np.empty(f.shape[0], dtype=np.int64)
    start = 0
    for k in view_sizes:
        rows, cols = linear_sum_assignment(f[start:start + k])
        labels[start + rows] = cols
        start += k
    return torch.as_tensor(labels, device=cost.device)


def assign_to_pivots(u: torch.Tensor, pivots: torch.Tensor, view_sizes, assignment: str = "greedy",
                     distinct: bool = True) -> torch.Tensor:
    """Universe id of every item: distinct within each view (greedy or Hungarian), or, without
    distinctness, simply the nearest pivot."""
    cost = pivot_costs(u, pivots)
    if not distinct:
        return cost.argmin(dim=1)
    return greedy_assign(cost, view_sizes) if assignment == "greedy" else hungarian_assign(cost, view_sizes)


# --- the whole algorithm ---------------------------------------------------------------------------------
def check_options(n, view_sizes, num_objects, eig_threshold, distinct, assignment, method):
    if assignment not in ASSIGNMENTS:
        raise ValueError(f"assignment must be one of {ASSIGNMENTS}, got {assignment!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    check_positive(eig_threshold, "eig_threshold")
    if num_objects is not None:
        if isinstance(num_objects, bool) or not isinstance(num_objects, (int, np.integer)) or not 1 <= num_objects <= n:
            raise ValueError(f"num_objects must be an integer in 1..{n}, got {num_objects!r}")
        if distinct and num_objects < max(view_sizes):
            raise ValueError(f"num_objects={num_objects} is smaller than the largest view ({max(view_sizes)} "
                             "items): distinct labels within a view are impossible")


def match(affinity, view_sizes, *, num_objects: int | None = None, eig_threshold: float = 0.5,
          distinct: bool = True, assignment: str = "greedy", device=None, method: str = "auto") -> Matching:
    """Consistent multi-view matching of n items (rows ordered view by view) from an n×n affinity.

    affinity: numpy array, torch tensor (dense or sparse) or scipy sparse matrix, binary or weighted (>= 0).
    view_sizes: items per view. num_objects: universe size m (estimated from the spectrum when None).
    distinct: items of one view are distinct objects (per-view assignment); False lets them merge.
    assignment: "greedy" (the reference's) or "hungarian". method: "auto" (sparse from SPARSE_MIN_ITEMS
    items on), "dense" or "sparse". Result tensors live on `device`, else the input's device.
    """
    if not (isinstance(affinity, (torch.Tensor, np.ndarray)) or is_sparse_input(affinity)):
        try:
            affinity = np.asarray(affinity, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"affinity is not a numeric array: {err}") from None
    check_shape(tuple(affinity.shape))
    n = affinity.shape[0]
    view_sizes = check_view_sizes(view_sizes, n)
    check_options(n, view_sizes, num_objects, eig_threshold, distinct, assignment, method)
    dev, dtype = resolve_device(affinity, device), resolve_dtype(affinity)
    if method == "sparse" or (method == "auto" and n >= SPARSE_MIN_ITEMS):
        from .sparse import sparse_spectral_embedding
        u = sparse_spectral_embedding(affinity, view_sizes, num_objects, eig_threshold, distinct)
        u = u.to(device=dev, dtype=dtype)
    else:
        a = as_dense_affinity(affinity.to_dense() if is_sparse_input(affinity) and hasattr(affinity, "to_dense")
                              else (affinity.toarray() if is_sparse_input(affinity) else affinity), dev, dtype)
        u = dense_spectral_embedding(a, view_sizes, num_objects, eig_threshold, distinct)
    m = u.shape[1]
    pivots = pick_pivots(u, m)
    labels = assign_to_pivots(u, pivots, view_sizes, assignment, distinct)
    return matching_from_labels(labels, m, view_sizes, dtype=dtype)


def dense_spectral_embedding(a: torch.Tensor, view_sizes, num_objects, eig_threshold, distinct) -> torch.Tensor:
    """Steps 1–6 on a dense tensor: the row-normalised n×m embedding."""
    p = symmetrise_and_force_distinct(a, view_sizes, distinct)
    laplacian, adjacency, degree = build_laplacian(p)
    lap_nrm = normalise_laplacian(laplacian, degree)
    blocks = block_eigendecomposition(lap_nrm, adjacency)
    if num_objects is None:
        values = torch.cat([b.values.reshape(-1) for b in blocks])
        num_objects = estimate_universe_size(values, view_sizes, eig_threshold, distinct)
    return embed(smallest_eigenvectors(blocks, a.shape[0], num_objects))
