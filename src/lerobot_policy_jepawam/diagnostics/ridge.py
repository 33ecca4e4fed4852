"""The one probe of every analysis (paper appendix: "the same ridge linear probe"): ridge regression on standardised
frozen features, its strength chosen on the validation episodes only. A classifier is ridge onto one-hot targets,
predicting the largest output.

The features are standardised by their training mean and deviation, so the strengths are relative: α = n × ALPHAS
for n training samples, where n is about the mean eigenvalue of the standardised features' Gram matrix. One SVD of
the training features gives every strength's solution.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ALPHAS = np.logspace(-4, 4, 17)


@dataclass
class Ridge:
    mean: np.ndarray
    scale: np.ndarray
    target_mean: np.ndarray
    coef: np.ndarray  # (D, K)
    alpha: float

    def predict(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.scale @ self.coef + self.target_mean


def ridge_path(x: np.ndarray, y: np.ndarray) -> list[Ridge]:
    """Ridge fits of (n, K) targets `y` on (n, D) features `x`, one per strength of ALPHAS, weakest first."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    mean, scale = x.mean(0), x.std(0)
    scale[scale == 0] = 1.0  # a feature constant over the training samples carries nothing either way
    target_mean = y.mean(0)
    u, s, vt = np.linalg.svd((x - mean) / scale, full_matrices=False)
    projected = u.T @ (y - target_mean)
    return [Ridge(mean, scale, target_mean, vt.T @ ((s / (s**2 + alpha))[:, None] * projected), float(alpha))
            for alpha in ALPHAS * len(x)]


def select(x_train: np.ndarray, y_train: np.ndarray, x_val: np.ndarray,
           score: Callable[[np.ndarray], float]) -> Ridge:
    """The fit whose validation predictions score highest; of equal scores, the most regularised."""
    fits = ridge_path(x_train, y_train)
    scores = [score(fit.predict(x_val)) for fit in fits]
    return fits[max(range(len(fits)), key=lambda i: (scores[i], i))]


def one_hot(labels: np.ndarray, classes: int) -> np.ndarray:
    return np.eye(classes)[labels]


def r2_per_output(target: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """R² of each output column; NaN where the target does not vary."""
    total = ((target - target.mean(0)) ** 2).sum(0)
    residual = ((target - prediction) ** 2).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, 1 - residual / total, np.nan)


def mean_r2(target: np.ndarray, prediction: np.ndarray) -> float:
    r2 = r2_per_output(target, prediction)
    return float(np.nanmean(r2)) if np.isfinite(r2).any() else -np.inf
