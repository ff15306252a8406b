"""DUO's xi_D (paper section 4.3): one representative query per cluster of reward differences.

Each query is represented by its per-step ensemble-mean reward difference
dr = r(second) - r(first), a vector of length H. k-means (scikit-learn) runs for K = 1..K_max;
K is chosen by the elbow of the inertia curve, and from each cluster the query nearest its
centre (mean squared error) is asked.

The elbow rule (the paper leaves it open): scale K and inertia to [0, 1] over the scanned
range and take the K farthest from the straight line between the first and the last point
(the "knee" of a convex decreasing curve). With fewer than three points there is no interior
point: K_max = 1 gives 1, K_max = 2 gives 2 unless both points have the same inertia.
If every inertia is 0 (identical queries) K = 1.

The scan seeds every K from one k-means++ sequence of K_max centres (scikit-learn's
`kmeans_plusplus`): k-means++ picks centres one after another, so its first K centres are a
k-means++ seeding for K. Seeding once instead of once per K makes the scan over K = 1..100
several times faster; each K then runs scikit-learn's Lloyd iterations from its seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.cluster import KMeans, kmeans_plusplus

ELBOW_RULES = ("chord", "ev90")
EV_SHARE = 0.9  # `duo-ev90`'s share of the one-cluster spread that its K must explain


def explained_variance_k(inertias: np.ndarray, share: float = EV_SHARE) -> int:
    """The other elbow rule measured (`duo-ev90`): the smallest K whose clusters explain `share`
    of the spread that one cluster leaves, i.e. inertia(K) <= (1 - share) inertia(1)."""
    inertias = np.asarray(inertias, dtype=np.float64)
    if len(inertias) == 0:
        raise ValueError("no inertia to choose from")
    if inertias[0] <= 0:
        return 1
    below = np.flatnonzero(inertias <= (1.0 - share) * inertias[0])
    return int(below[0]) + 1 if len(below) else len(inertias)


def elbow(inertias: np.ndarray) -> int:
    """The chosen K (1-based) for inertias of K = 1..len(inertias)."""
    inertias = np.asarray(inertias, dtype=np.float64)
    n = len(inertias)
    if n == 0:
        raise ValueError("no inertia to choose from")
    if n == 1 or inertias[0] <= 0:
        return 1
    if n == 2:
        return 1 if np.isclose(inertias[1], inertias[0]) else 2
    x = np.linspace(0.0, 1.0, n)
    y = (inertias - inertias.min()) / max(inertias.max() - inertias.min(), 1e-12)
    # distance from (x, y) to the chord from (0, y0) to (1, y_last), up to a constant factor
    distance = np.abs((y[-1] - y[0]) * x - (y - y[0]))
    return int(np.argmax(distance)) + 1


@dataclass(frozen=True)
class Clusters:
    chosen: np.ndarray  # indices into the features, one per cluster, in cluster order
    labels: np.ndarray  # cluster of every feature row
    sizes: np.ndarray  # size of each cluster
    k: int
    inertias: np.ndarray  # for K = 1..K_max


def representatives(features: np.ndarray, max_k: int, seed: int, rule: str = "chord") -> Clusters:
    """Cluster rows of `features` [N, H] with the elbow-chosen K; the row nearest each centre.
    `rule`: "chord" (the farthest point from the chord, the default) or "ev90"."""
    if rule not in ELBOW_RULES:
        raise ValueError(f"unknown elbow rule {rule!r}; choose from {', '.join(ELBOW_RULES)}")
    features = np.asarray(features, dtype=np.float64)
    max_k = max(1, min(max_k, len(features)))
    seeds, _ = kmeans_plusplus(features, max_k, random_state=seed)
    models = [KMeans(n_clusters=k, init=seeds[:k], n_init=1).fit(features) for k in range(1, max_k + 1)]
    inertias = np.array([m.inertia_ for m in models])
    k = elbow(inertias) if rule == "chord" else explained_variance_k(inertias)
    model = models[k - 1]
    chosen, sizes = nearest_to_centres(features, model.labels_, model.cluster_centers_)
    return Clusters(chosen, model.labels_, sizes, k, inertias)


def nearest_to_centres(features: np.ndarray, labels: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per non-empty cluster, in cluster order: the member nearest its centre (mean squared
    error) and the cluster's size. A cluster can end up empty when the rows have fewer distinct
    values than K (duplicate queries); it has no representative and is left out."""
    chosen, sizes = [], []
    for cluster, centre in enumerate(centres):
        members = np.flatnonzero(labels == cluster)
        if len(members) == 0:
            continue
        chosen.append(members[np.argmin(((features[members] - centre) ** 2).mean(axis=1))])
        sizes.append(len(members))
    return np.array(chosen, dtype=np.int64), np.array(sizes, dtype=np.int64)
