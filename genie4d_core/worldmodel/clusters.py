"""Objects in a labelled point cloud: single-linkage clusters, shared by the world-model runner
(:mod:`.rollout`) and the perceived training views (:mod:`.perceived`)."""
from __future__ import annotations

import numpy as np

CLUSTER_LINK_M = 0.3
"""Single-linkage distance of the object clusters [m]."""
SPACING_LINKS = 3.0
"""Where the points are sparser, the link is this many median nearest-neighbour distances."""
MIN_OBJECT_POINTS = 8
"""Fewest points of an object."""


def cluster_points(points: np.ndarray, link_m: float) -> np.ndarray:
    """(N, 3) -> (N,) cluster index (single linkage at link_m, or at ``SPACING_LINKS`` x the median
    nearest-neighbour distance where that is larger; via a KD-tree)."""
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    if len(points) > 1:
        nn = tree.query(points, k=2)[0][:, 1]
        link_m = max(link_m, SPACING_LINKS * float(np.median(nn)))
    pairs = tree.query_pairs(link_m, output_type="ndarray")
    from scipy.sparse import coo_matrix

    n = len(points)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    return connected_components(g, directed=False)[1]
