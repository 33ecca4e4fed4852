"""95 % intervals from 1,000 paired episode-level bootstrap resamples (paper appendix).

A resample draws the test episodes with replacement; every sample of a drawn episode comes along, as many times as
the episode was drawn. The probes stay as trained: only the test set is resampled. "Paired": both representations
of an analysis are scored on the same resamples, so the interval of their difference is the difference's own. A
resample is a row of per-episode counts, and every statistic here is computed from per-episode sums under those
counts, so 1,000 resamples cost a matrix product each.
"""

import numpy as np

RESAMPLES = 1000


def resample_counts(episodes: int, seed: int, resamples: int = RESAMPLES) -> np.ndarray:
    """(resamples, episodes) how often each test episode is drawn in each resample."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(episodes, np.full(episodes, 1 / episodes), size=resamples).astype(np.float64)


def interval(values: np.ndarray) -> list[float]:
    """The 2.5th and 97.5th percentiles of a statistic over the resamples."""
    lo, hi = np.nanpercentile(values, [2.5, 97.5])
    return [float(lo), float(hi)]


def per_episode(values: np.ndarray, episode: np.ndarray, episodes: int) -> np.ndarray:
    """(episodes, ...) sums of per-sample `values` by the sample's test episode."""
    values = np.asarray(values, np.float64)
    sums = np.zeros((episodes, *values.shape[1:]))
    np.add.at(sums, episode, values)
    return sums


def ratio(counts: np.ndarray, numerator: np.ndarray, denominator: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """(resamples,) the sum of per-sample `numerator` over the sum of `denominator`, over each resample's samples:
    a mean where the denominator is 1 for each sample, or a mean over the samples it marks."""
    episodes = counts.shape[1]
    return (counts @ per_episode(numerator, episode, episodes)) / (counts @ per_episode(denominator, episode, episodes))


def r2(counts: np.ndarray, target: np.ndarray, prediction: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """(resamples, outputs) R² of each output column over each resample's samples; NaN where the target does not
    vary in a resample."""
    episodes = counts.shape[1]
    size = counts @ per_episode(np.ones(len(episode)), episode, episodes)
    total = counts @ per_episode(target, episode, episodes)
    squares = counts @ per_episode(target**2, episode, episodes)
    errors = counts @ per_episode((target - prediction) ** 2, episode, episodes)
    spread = squares - total**2 / size[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(spread > 1e-12 * squares, 1 - errors / spread, np.nan)


def median(counts: np.ndarray, values: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """(resamples,) the median of per-sample `values` over each resample's samples (the lower one of an even
    count)."""
    order = np.argsort(values)
    weights = counts[:, episode[order]]
    cumulative = weights.cumsum(1)
    middle = np.argmax(cumulative >= cumulative[:, -1:] / 2, axis=1)
    return np.asarray(values)[order][middle]


def identity(episodes: int) -> np.ndarray:
    """The one 'resample' that is the test set itself: point estimates by the same functions."""
    return np.ones((1, episodes))
