"""The k-means background summary of Kernel SHAP (Paper B §3.3), without importing the shap package.

``shap.kmeans`` summarises the background states by scikit-learn's ``KMeans(k, random_state=0, n_init=10)``,
moves every centre's coordinate to the nearest value that feature takes in the data (so a discrete feature
keeps a valid value; the first such row on ties) and weights each centre by the share of the states
assigned to it. This
is the same computation (tested equal to ``shap.kmeans`` bit for bit), for the native backend: importing
shap costs about 0.3 s and 250 MiB of memory (numba, llvmlite, matplotlib), which the native backend does
not otherwise need. States are checked finite before they get here, so shap's mean imputation of NaN has
nothing to do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Background", "kmeans_background"]


@dataclass(frozen=True)
class Background:
    """Weighted background centres, named as shap's ``DenseData`` (``data``, ``weights``)."""

    data: np.ndarray
    weights: np.ndarray


def kmeans_background(states: np.ndarray, k: int) -> Background:
    """``k`` weighted centres summarising ``states`` ``(n, d)``, as ``shap.kmeans(states, k)`` computes them."""
    from sklearn.cluster import KMeans

    X = np.asarray(states, dtype=np.float64)
    km = KMeans(n_clusters=int(k), random_state=0, n_init=10).fit(X)
    centres = np.array(km.cluster_centers_, dtype=np.float64)
    for j in range(X.shape[1]):  # each coordinate to the nearest value of its feature (first row on ties)
        nearest = np.abs(X[None, :, j] - centres[:, j, None]).argmin(axis=1)
        centres[:, j] = X[nearest, j]
    weights = 1.0 * np.bincount(km.labels_, minlength=int(k))
    weights /= np.sum(weights)  # shares of the states, as shap's DenseData normalises them
    return Background(centres, weights)
