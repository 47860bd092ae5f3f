"""Initial poses of all cameras from pairwise rigid fits: maximum-weight spanning tree rooted at the reference.

Every camera gets the chain of its strongest pairwise links to the reference (weight = inlier count), so no
initial guess is needed. Cameras the tree cannot reach stay unplaced (reported as failed, never guessed).
The joint solver (solver.py) then uses all pairs, not only the tree's edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spark_cli.geometry import se3


@dataclass
class Edge:
    i: int
    j: int
    T_ij: np.ndarray  # (4,4) maps camera-j points into camera i: T_i^-1 T_j
    weight: float  # inlier count (or equivalent support)
    cov: np.ndarray  # (6,6) covariance of a left increment of T_ij (in frame i)
    source: str = "features"


def adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint of T for left increments ordered [rotation, translation]."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


def spanning_tree(n: int, edges: list[Edge], ref: int) -> tuple[list[np.ndarray | None], list[np.ndarray | None], list[Edge]]:
    """Poses T_ref_cam (None if unreachable), their covariances, and the tree edges used (Kruskal, max weight)."""
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    tree: list[Edge] = []
    for e in sorted(edges, key=lambda e: -e.weight):
        a, b = find(e.i), find(e.j)
        if a != b:
            parent[a] = b
            tree.append(e)
    adj: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {k: [] for k in range(n)}
    for e in tree:
        adj[e.i].append((e.j, e.T_ij, e.cov))
        # Reverse edge: T_ji = T_ij^-1; its covariance moves to frame j by the adjoint of T_ji.
        Tji = se3.inverse(e.T_ij)
        A = adjoint(Tji)
        adj[e.j].append((e.i, Tji, A @ e.cov @ A.T))
    poses: list[np.ndarray | None] = [None] * n
    covs: list[np.ndarray | None] = [None] * n
    poses[ref], covs[ref] = np.eye(4), np.zeros((6, 6))
    stack = [ref]
    while stack:
        i = stack.pop()
        for j, Tij, C in adj[i]:
            if poses[j] is None:
                poses[j] = poses[i] @ Tij
                A = adjoint(poses[i])
                covs[j] = covs[i] + A @ C @ A.T
                stack.append(j)
    return poses, covs, tree
