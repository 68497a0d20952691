"""CLEAR's steps (Fathian et al., T-RO 2020, Algorithm 1), one function each, on dense torch tensors.

Steps 1–4 have sparse twins in `steps_sparse`; steps 5–8 work on the eigenpairs and the embedding, whichever
path made them. Inputs are already validated (`clear.match` does that once).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components

from .eigen import EigenBlocks, batched_eigh, partial_dense_eigh
from .matching import csr_from_dense, view_index

PARTIAL_EIGH_MIN = 512       # CPU components from this size: only the wanted pairs (measured, eval/bench/bench_clear.py)
PIVOT_GRAM_MAX_ITEMS = 1024  # up to this, pivot search precomputes |U Uᵀ| instead of one matvec per pivot (above, the
                             # n² product costs more than the m matvecs it saves: 0.2 s of 0.6 at n = 4000, m = 40)
SPARSE_EMBEDDING_SHARE = 0.2  # above that many items, pivot costs from a sparse U when under this share is nonzero


# --- step 1 -------------------------------------------------------------------------------------------
def symmetrise_and_force_distinct(affinity: torch.Tensor, view_sizes, distinct: bool = True) -> torch.Tensor:
    """P = (A + Aᵀ)/2; with `distinct`, each view's own block becomes the identity (no two items of one view
    can be the same object, and an item is itself)."""
    p = (affinity + affinity.T) / 2
    if distinct:
        start = 0
        for k in view_sizes:
            p[start:start + k, start:start + k] = torch.eye(k, dtype=p.dtype, device=p.device)
            start += k
    return p


# --- step 2 -------------------------------------------------------------------------------------------
def build_laplacian(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Adjacency A = P without its diagonal, degree D = row sums of A, Laplacian L = D − A."""
    adjacency = p.clone()
    adjacency.diagonal().zero_()
    degree = adjacency.sum(dim=1)
    laplacian = -adjacency
    laplacian.diagonal().copy_(degree)
    return laplacian, adjacency, degree


# --- step 3 -------------------------------------------------------------------------------------------
def normalise_laplacian(laplacian: torch.Tensor, degree: torch.Tensor) -> torch.Tensor:
    """L_nrm = (D+I)^-½ L (D+I)^-½ — the +I keeps isolated items (degree 0) finite. Overwrites L."""
    scale = (degree + 1).rsqrt()
    return laplacian.mul_(scale[:, None]).mul_(scale[None, :])


# --- step 4 -------------------------------------------------------------------------------------------
def component_labels(adjacency_pattern) -> np.ndarray:
    """Connected component of every item (scipy, on the CPU: only the nonzero pattern travels)."""
    if isinstance(adjacency_pattern, torch.Tensor) and adjacency_pattern.shape[0] <= 1024:
        adjacency_pattern = (adjacency_pattern != 0).cpu().numpy()  # small: scipy's own conversion is quicker
    elif isinstance(adjacency_pattern, torch.Tensor):
        n = adjacency_pattern.shape[0]
        rows, cols = (t.cpu().numpy() for t in torch.nonzero(adjacency_pattern, as_tuple=True))
        adjacency_pattern = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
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


def block_eigendecomposition(lap_nrm: torch.Tensor, adjacency: torch.Tensor, need: int,
                             threshold: float | None) -> list[EigenBlocks]:
    """Eigen-decompose L_nrm one connected component at a time (it is block diagonal under that ordering),
    keeping the pairs steps 5–6 may use: the `need` smallest and all below `threshold`. Equally sized
    components share one batched eigh; a large component on the CPU gets a partial solver."""
    out = []
    for group in group_components(component_labels(adjacency)):
        idx = torch.as_tensor(group, device=lap_nrm.device)
        s = group.shape[1]
        if s < PARTIAL_EIGH_MIN or lap_nrm.device.type != "cpu":
            out.append(batched_eigh(lap_nrm[idx[:, :, None], idx[:, None, :]], idx, min(s, need), threshold))
            continue
        for comp in idx:
            block = lap_nrm if s == lap_nrm.shape[0] else lap_nrm[comp[:, None], comp[None, :]]
            values, vectors = partial_dense_eigh(block.numpy(), min(s, need), threshold)
            out.append(EigenBlocks(comp[None, :], torch.from_numpy(values)[None, :],
                                   torch.from_numpy(np.ascontiguousarray(vectors))[None, :, :]))
    return out


# --- step 5 -------------------------------------------------------------------------------------------
def _estimate_universe_size(eigenvalues: torch.Tensor, view_sizes, eig_threshold: float = 0.5,
                           distinct: bool = True) -> int:
    """m = number of eigenvalues of L_nrm below the threshold; with `distinct`, at least the largest view
    (every item of a view needs its own object)."""
    m = int((eigenvalues < eig_threshold).sum())
    if distinct:
        m = max(m, max(view_sizes))
    return min(max(m, 1), eigenvalues.numel())


def eigenpairs_wanted(view_sizes, num_objects, eig_threshold, distinct) -> tuple[int, float | None]:
    """What step 4 must hand on: the m given, or enough for step 5's rule (every pair below the threshold
    and at least the largest view)."""
    if num_objects is not None:
        return num_objects, None
    return (max(view_sizes) if distinct else 1), eig_threshold


# --- step 6 -------------------------------------------------------------------------------------------
def _smallest_eigenvectors(blocks: list[EigenBlocks], n: int, m: int) -> torch.Tensor:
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


def embedding_from_blocks(blocks: list[EigenBlocks], n: int, view_sizes, num_objects, eig_threshold,
                          distinct) -> torch.Tensor:
    """Steps 5–6: m (unless given), then the row-normalised n×m embedding."""
    if num_objects is None:
        values = torch.cat([b.values.reshape(-1) for b in blocks])
        num_objects = _estimate_universe_size(values, view_sizes, eig_threshold, distinct)
    return embed(_smallest_eigenvectors(blocks, n, num_objects))


def embed(u0: torch.Tensor) -> torch.Tensor:
    """Row-normalise the spectral embedding (a row with no mass in the kept subspace stays zero)."""
    norms = torch.linalg.vector_norm(u0, dim=1, keepdim=True)
    return u0 / norms.clamp_min(torch.finfo(u0.dtype).tiny)


# --- step 7 -------------------------------------------------------------------------------------------
def pick_pivots(u: torch.Tensor, m: int) -> torch.Tensor:
    """Cluster centres: row 0 first, then repeatedly the row least aligned (smallest summed |⟨u_i, u_p⟩|)
    with the pivots chosen so far. Returns the m pivot row indices."""
    n = u.shape[0]
    if n > PIVOT_GRAM_MAX_ITEMS and u.device.type == "cpu":
        return pick_pivots_by_component(u, m)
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


def _embedding_components(u: np.ndarray) -> tuple[np.ndarray, dict]:
    """U is block diagonal up to the order of its rows and columns (each eigenvector lives on one connected
    component): every row's block, and each block's (rows, columns, U restricted to them)."""
    n, m = u.shape
    r, c = np.nonzero(u)
    pattern = sp.coo_matrix((np.ones(r.size, dtype=np.int8), (r, n + c)), shape=(n + m, n + m))
    _, labels = connected_components(pattern, directed=False)
    row_block, col_block = labels[:n], labels[n:]
    rows_of, cols_of = _groups_of(row_block), _groups_of(col_block)
    empty = np.zeros(0, dtype=np.int64)
    blocks = {}
    for b, rows in rows_of.items():
        cols = cols_of.get(b, empty)   # rows with no mass in the kept subspace form a block without columns
        blocks[b] = (rows, cols, u[np.ix_(rows, cols)])
    return row_block, blocks


def _groups_of(labels: np.ndarray) -> dict[int, np.ndarray]:
    """For each distinct label, the (ascending) indices that carry it."""
    order = np.argsort(labels, kind="stable")
    values, starts = np.unique(labels[order], return_index=True)
    return dict(zip(values.tolist(), np.split(order, starts[1:])))


def pick_pivots_by_component(u: torch.Tensor, m: int) -> torch.Tensor:
    """pick_pivots for a CPU embedding of many items: a pivot's row overlaps only the rows of its own block
    (`_embedding_components`), so each step adds to that block's scores alone (every other row gains exactly 0).
    In numpy: 200 steps of a few tiny operations each, where torch's per-call overhead dominated."""
    un = u.numpy()
    row_block, blocks = _embedding_components(un)
    pivots = np.zeros(m, dtype=np.int64)
    score = np.zeros(un.shape[0], dtype=un.dtype)
    score[0] = np.inf   # a taken row scores +inf, so argmin skips it (inf + x stays inf)
    last = 0
    for k in range(1, m):
        rows, cols, block = blocks[row_block[last]]
        score[rows] += np.abs(block @ un[last, cols])
        last = int(score.argmin())
        pivots[k] = last
        score[last] = np.inf
    return torch.from_numpy(pivots)


# --- step 8 -------------------------------------------------------------------------------------------
def _pivot_costs(u: torch.Tensor, pivots: torch.Tensor) -> torch.Tensor:
    """F = 1 − U Cᵀ with C the pivot rows. A large CPU embedding is mostly zeros (block diagonal by component):
    there a sparse U takes the product in a third of the dense one's time."""
    if u.device.type == "cpu" and u.shape[0] > PIVOT_GRAM_MAX_ITEMS:
        un = u.numpy()
        if np.count_nonzero(un) < SPARSE_EMBEDDING_SHARE * un.size:
            return torch.from_numpy(1 - csr_from_dense(un) @ un[pivots.numpy()].T)
    return 1 - u @ u[pivots].T


def greedy_assign(cost: torch.Tensor, view_sizes) -> torch.Tensor:
    """Per view, distinct columns by the reference's greedy rule: each unassigned row bids for its cheapest
    free column, the cheapest bid (then the lowest row) wins a contested column, repeat. All views at once, on
    the rows still unassigned: a row's bid is recomputed only when its column was taken."""
    n, m = cost.shape
    dev = cost.device
    vid = view_index(view_sizes, device=dev)
    free = torch.ones(len(view_sizes) * m, dtype=torch.bool, device=dev)  # (view, column) flattened
    labels = torch.full((n,), -1, dtype=torch.long, device=dev)
    rows = torch.arange(n, device=dev)   # within a view the global row order is the view's own
    bid, col = cost.min(dim=1)           # every column is free at first
    inf = torch.tensor(float("inf"), dtype=cost.dtype, device=dev)
    while rows.numel():
        key = vid[rows] * m + col
        best = torch.full((free.numel(),), float("inf"), dtype=cost.dtype, device=dev).scatter_reduce(
            0, key, bid, reduce="amin")
        cheapest = bid == best[key]
        first = torch.full((free.numel(),), n, dtype=torch.long, device=dev).scatter_reduce(
            0, key, torch.where(cheapest, rows, n), reduce="amin")
        win = cheapest & (rows == first[key])
        labels[rows[win]] = col[win]
        free[key[win]] = False
        keep = ~win
        rows, col, bid, key = rows[keep], col[keep], bid[keep], key[keep]
        stale = torch.nonzero(~free[key]).reshape(-1)   # their column went this round: bid again
        if stale.numel():
            r = rows[stale]
            open_ = free.view(-1, m)[vid[r]]
            bid[stale], col[stale] = torch.where(open_, cost[r], inf).min(dim=1)
    return labels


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
    cost = _pivot_costs(u, pivots)
    if not distinct:
        return cost.argmin(dim=1)
    return greedy_assign(cost, view_sizes) if assignment == "greedy" else hungarian_assign(cost, view_sizes)
