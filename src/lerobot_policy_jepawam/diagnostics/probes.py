"""The paper's five analyses of the frozen targets (appendix, "Transition Information in the Joint Current-Future
Target" and "Spatial Diagnostic of the Joint Target"). Each probe is ridge (`ridge.py`) trained on the training
episodes, its strength chosen on the validation episodes and scored on the test episodes, with paired bootstrap
intervals over the test episodes (`bootstrap.py`):

- gap: six-way gap classification with the future frame fixed, from four representations;
- unseen_gap: gap regression trained on gaps of {0, 2, 4} steps and tested on {1, 3, 5}, as mean absolute error in
  frames; its strength is chosen on validation episodes at the training gaps, so nothing of the unseen gaps is seen;
- residual: the robot-state trajectory between t and t+δ less the straight line from s_t to s_t+δ, R² at each
  intermediate step (the mean over state dimensions) and their mean;
- displacement: s_t+δ - s_t, the mean R² over state dimensions;
- spatial: `spatial.spatial_diagnostic`, on the held-out transitions.
R² leaves out a state dimension that does not vary over the test samples (at that step); the result counts them.
"""

import warnings

import numpy as np

from lerobot_policy_jepawam.diagnostics import bootstrap
from lerobot_policy_jepawam.diagnostics.features import Features
from lerobot_policy_jepawam.diagnostics.ridge import mean_r2, one_hot, select
from lerobot_policy_jepawam.diagnostics.sampling import (
    GAP_STEPS,
    SEEN_GAPS,
    TEST,
    TRAIN,
    UNSEEN_GAPS,
    VALIDATION,
    Design,
)
from lerobot_policy_jepawam.diagnostics.spatial import spatial_diagnostic

PROBES = ("gap", "unseen_gap", "residual", "displacement", "spatial")
NEEDS_STATE = ("residual", "displacement")


class Samples:
    """An analysis' samples that train and validate its probe (of those `fit` marks) and that test it (of those
    `scored` marks), and each test sample's position among the test episodes."""

    def __init__(self, design: Design, sample_episode: np.ndarray, fit: np.ndarray | bool = True,
                 scored: np.ndarray | bool = True):
        role = design.split[sample_episode]
        self.train, self.validation = (role == TRAIN) & fit, (role == VALIDATION) & fit
        self.test = (role == TEST) & scored
        self.test_episode = np.searchsorted(np.flatnonzero(design.split == TEST), sample_episode[self.test])


def _nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    with warnings.catch_warnings():  # a step whose every dimension is constant stays NaN, without a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def _listed(values: np.ndarray) -> list[float | None]:
    """Per-step or per-dimension values for the JSON report, None where undefined (a constant target)."""
    return [None if np.isnan(v) else float(v) for v in values]


def estimate(counts: np.ndarray, statistic) -> dict:
    """`statistic(counts)` -> (resamples,) on the test set itself and its 95 % bootstrap interval."""
    value = float(statistic(bootstrap.identity(counts.shape[1]))[0])
    return {"value": value, "ci": bootstrap.interval(statistic(counts))}


def paired(counts: np.ndarray, first, second) -> dict:
    return estimate(counts, lambda c: first(c) - second(c))


def gap_representations(features: Features, design: Design) -> dict[str, np.ndarray]:
    future, current = features.pooled(design.pair_future), features.pooled(design.pair_current)
    return {"future": future, "current": current, "endpoint_diff": future - current, "joint": features.pair_joint}


def transition_representations(features: Features, design: Design) -> dict[str, np.ndarray]:
    start, end = features.pooled(design.transition_start), features.pooled(design.transition_end)
    return {"endpoint_diff": end - start, "joint": features.transition_joint}


def gap_decoding(features: Features, design: Design, counts: np.ndarray) -> dict:
    labels, s = design.pair_gap, Samples(design, design.pair_episode)
    result = {"gaps_frames": [k * design.step for k in range(GAP_STEPS)], "test_pairs": int(s.test.sum())}
    accuracy = {}
    for name, x in gap_representations(features, design).items():
        probe = select(x[s.train], one_hot(labels[s.train], GAP_STEPS), x[s.validation],
                       lambda p: float((p.argmax(1) == labels[s.validation]).mean()))
        predicted = probe.predict(x[s.test]).argmax(1)
        correct = (predicted == labels[s.test]).astype(float)
        accuracy[name] = lambda c, correct=correct: 100 * bootstrap.ratio(c, correct, np.ones_like(correct),
                                                                          s.test_episode)
        confusion = np.zeros((GAP_STEPS, GAP_STEPS), int)  # rows: true gap, columns: predicted
        np.add.at(confusion, (labels[s.test], predicted), 1)
        result[name] = estimate(counts, accuracy[name]) | {"alpha": probe.alpha, "confusion": confusion.tolist()}
    result["joint_minus_endpoint_diff"] = paired(counts, accuracy["joint"], accuracy["endpoint_diff"])
    return result


def unseen_gap(features: Features, design: Design, counts: np.ndarray) -> dict:
    gaps = design.pair_gap
    s = Samples(design, design.pair_episode, fit=np.isin(gaps, SEEN_GAPS), scored=np.isin(gaps, UNSEEN_GAPS))
    frames, tested = (gaps * design.step).astype(float), gaps[s.test]
    rows = {str(k * design.step): tested == k for k in UNSEEN_GAPS}
    rows |= {"interpolation": np.isin(tested, UNSEEN_GAPS[:2]), "overall": np.ones(len(tested), bool)}
    result, overall = {"train_gaps_frames": [k * design.step for k in SEEN_GAPS]}, {}
    representations = gap_representations(features, design)
    for name in ("endpoint_diff", "joint"):
        x = representations[name]
        probe = select(x[s.train], frames[s.train, None], x[s.validation],
                       lambda p: -float(np.abs(p[:, 0] - frames[s.validation]).mean()))
        error = np.abs(probe.predict(x[s.test])[:, 0] - frames[s.test])
        mae = {row: (lambda c, m=mask, e=error: bootstrap.ratio(c, e * m, m.astype(float), s.test_episode))
               for row, mask in rows.items()}
        result[name] = {row: estimate(counts, statistic) for row, statistic in mae.items()} | {"alpha": probe.alpha}
        overall[name] = mae["overall"]
    result["endpoint_diff_minus_joint"] = paired(counts, overall["endpoint_diff"], overall["joint"])
    return result


def _r2_probe(x: np.ndarray, target: np.ndarray, s: Samples):
    """The probe of (n, J) `target` from `x` and its test R² per output under resample counts."""
    probe = select(x[s.train], target[s.train], x[s.validation], lambda p: mean_r2(target[s.validation], p))
    prediction = probe.predict(x[s.test])
    return probe, lambda c: bootstrap.r2(c, target[s.test], prediction, s.test_episode)


def _per_step(r2, steps: int, dims: int):
    """(resamples, steps) R² per intermediate step, the mean over state dimensions, from `r2`'s per output."""
    return lambda c: _nanmean(r2(c).reshape(len(c), steps, dims), axis=2)


def residual_target(states: np.ndarray, design: Design) -> np.ndarray:
    """(T, δ-1, S) r_k = s_t+k - ((1 - k/δ) s_t + k/δ s_t+δ) for k = 1..δ-1."""
    path = states[design.transition_start[:, None] + np.arange(design.delta + 1)]
    k = (np.arange(1, design.delta) / design.delta)[:, None]
    return path[:, 1:-1] - ((1 - k) * path[:, :1] + k * path[:, -1:])


COMPARED = (("joint", "endpoint_diff"),)  # the frozen analyses' paired difference: first minus second


def residual_trajectory(features: Features | None, design: Design, states: np.ndarray, counts: np.ndarray,
                        representations: dict[str, np.ndarray] | None = None, compared=COMPARED) -> dict:
    """(c) of each of `representations` (per transition; default the endpoint difference and the joint target of
    `features`), and the paired difference of each pair of names in `compared`."""
    target = residual_target(states, design)
    _, steps, dims = target.shape
    s = Samples(design, design.transition_episode)
    result, means, per_step = {"steps": steps, "state_dims": dims}, {}, {}
    for name, x in (representations or transition_representations(features, design)).items():
        probe, r2 = _r2_probe(x, target.reshape(len(target), -1), s)
        step_r2 = _per_step(r2, steps, dims)
        means[name] = lambda c, step_r2=step_r2: _nanmean(step_r2(c), axis=1)
        point = r2(bootstrap.identity(counts.shape[1]))[0]
        per_step[name] = step_r2(bootstrap.identity(counts.shape[1]))[0]
        result[name] = estimate(counts, means[name]) | {
            "alpha": probe.alpha, "per_step": _listed(per_step[name]), "constant_outputs": int(np.isnan(point).sum())}
    for first, second in compared:
        difference = per_step[first] - per_step[second]
        result[f"{first}_minus_{second}"] = paired(counts, means[first], means[second]) | {
            f"steps_{first}_better": int((difference > 0).sum()),
            "per_step_range": [float(np.nanmin(difference)), float(np.nanmax(difference))]}
    return result


def endpoint_displacement(features: Features | None, design: Design, states: np.ndarray, counts: np.ndarray,
                          representations: dict[str, np.ndarray] | None = None, compared=COMPARED) -> dict:
    """(d), of `representations` and `compared` as `residual_trajectory`'s."""
    target = states[design.transition_end] - states[design.transition_start]
    s = Samples(design, design.transition_episode)
    result, means = {"state_dims": target.shape[1]}, {}
    for name, x in (representations or transition_representations(features, design)).items():
        probe, r2 = _r2_probe(x, target, s)
        means[name] = lambda c, r2=r2: _nanmean(r2(c), axis=1)
        point = r2(bootstrap.identity(counts.shape[1]))[0]
        result[name] = estimate(counts, means[name]) | {
            "alpha": probe.alpha, "per_dim": _listed(point), "constant_outputs": int(np.isnan(point).sum())}
    for first, second in compared:
        result[f"{first}_minus_{second}"] = paired(counts, means[first], means[second])
    return result


def analyse(probes: list[str], features: Features, design: Design, states: np.ndarray | None, seed: int) -> dict:
    """{probe: its result} of each of `probes`, all scored on the same bootstrap resamples of the test episodes."""
    test_episodes = np.flatnonzero(design.split == TEST)
    counts = bootstrap.resample_counts(len(test_episodes), seed)
    run = {
        "gap": lambda: gap_decoding(features, design, counts),
        "unseen_gap": lambda: unseen_gap(features, design, counts),
        "residual": lambda: residual_trajectory(features, design, states, counts),
        "displacement": lambda: endpoint_displacement(features, design, states, counts),
        "spatial": lambda: spatial_diagnostic(
            features.spatial_residual, features.rgb_change,
            np.searchsorted(test_episodes, design.transition_episode[features.spatial_transition]), counts),
    }
    return {probe: run[probe]() for probe in probes}
