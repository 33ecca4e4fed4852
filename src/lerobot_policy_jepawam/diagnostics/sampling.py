"""The probes' samples (paper appendix, "Transition Information in the Joint Current-Future Target"): which frames
each analysis pairs, and which episodes train, validate and test the probes.

The paper's frame counts are RoboTwin's, which LeRobot records at 25 fps (`RoboTwinEnvConfig.fps`): gaps of 0, 10,
..., 50 frames are 0 to 2 s in steps of 0.4 s, and its δ = 50 frames is 2 s. Here one gap step is `gap_seconds` at
the dataset's own fps, rounded to whole frames, and δ is five steps, as there, so the default keeps the paper's
seconds. Per episode:

- gap pairs: two future anchors f, each paired with O_{f-k·step} for k = 0..5 (the future fixed, six gaps);
- transitions: up to five starts t, each with its t+δ (residual, displacement and spatial analyses).

Splits are episode-disjoint and per task: 60 / 20 / 20 % of each task's episodes (the paper's 30 / 10 / 10 of 50).
"""

from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

PAPER_FPS = 25
PAPER_GAP_FRAMES = 10
PAPER_GAP_SECONDS = PAPER_GAP_FRAMES / PAPER_FPS
GAP_STEPS = 6  # gaps of 0..5 steps: the paper's {0, 10, 20, 30, 40, 50} frames
DELTA_STEPS = 5  # δ: the paper's 50 frames
SEEN_GAPS, UNSEEN_GAPS = (0, 2, 4), (1, 3, 5)  # the unseen-gap regression trains on {0, 20, 40}, tests on the rest
ANCHORS_PER_EPISODE = 2
TRANSITIONS_PER_EPISODE = 5  # the spatial diagnostic's five per held-out episode; the trajectory probes reuse them
EVAL_SHARE = 0.2  # of each task's episodes, for validation and again for test
MIN_EPISODES_PER_TASK = 3  # one each for train, validation and test
TRAIN, VALIDATION, TEST = 0, 1, 2


def gap_frames(gap_seconds: float, fps: float) -> int:
    """One gap step in the dataset's frames."""
    return round(gap_seconds * fps)


@dataclass(frozen=True)
class Episode:
    index: int
    task: str
    start: int  # global index of its first frame
    length: int


@dataclass
class Design:
    """Every sample of the five analyses, as global frame indices. Arrays are per gap pair (`pair_*`, P of them) or
    per transition (`transition_*`); `*_episode` is a position in `episodes`."""

    step: int  # frames per gap step
    episodes: list[Episode]
    split: np.ndarray  # (E,) TRAIN, VALIDATION or TEST
    pair_episode: np.ndarray
    pair_gap: np.ndarray  # in steps, 0..GAP_STEPS-1
    pair_current: np.ndarray
    pair_future: np.ndarray
    transition_episode: np.ndarray
    transition_start: np.ndarray
    left_out: dict[str, int] = field(default_factory=dict)  # why episodes were not used: how many

    @property
    def delta(self) -> int:
        return DELTA_STEPS * self.step

    @property
    def transition_end(self) -> np.ndarray:
        return self.transition_start + self.delta

    def frames_of(self, episode: int) -> np.ndarray:
        """The sorted global frames episode position `episode` needs, each once."""
        pairs, transitions = self.pair_episode == episode, self.transition_episode == episode
        return np.unique(np.concatenate([self.pair_current[pairs], self.pair_future[pairs],
                                         self.transition_start[transitions], self.transition_end[transitions]]))

    def summary(self) -> dict[str, int]:
        tasks = {e.task for e in self.episodes}
        return {"tasks": len(tasks), "train": int((self.split == TRAIN).sum()),
                "validation": int((self.split == VALIDATION).sum()), "test": int((self.split == TEST).sum()),
                "gap_pairs": len(self.pair_gap), "transitions": len(self.transition_start)}


def min_length(step: int) -> int:
    """An episode's frames the design needs: a gap of five steps, and two distinct anchors after it."""
    return DELTA_STEPS * step + ANCHORS_PER_EPISODE


SHORT = "episodes shorter than 5 gap steps + 2 frames"
FEW = f"episodes of tasks with fewer than {MIN_EPISODES_PER_TASK} long enough"


def _split(episodes: list[Episode], step: int, rng: np.random.Generator) -> tuple[list[Episode], list[int], dict]:
    """The usable episodes in global order and their split, drawn per task."""
    by_task, left_out = defaultdict(list), Counter()
    for e in episodes:
        if e.length >= min_length(step):
            by_task[e.task].append(e)
        else:
            left_out[SHORT] += 1
    split = {}
    for task in sorted(by_task):
        group = by_task[task]
        if len(group) < MIN_EPISODES_PER_TASK:
            left_out[FEW] += len(group)
            continue
        n_eval = max(1, round(EVAL_SHARE * len(group)))
        roles = [TRAIN] * (len(group) - 2 * n_eval) + [VALIDATION] * n_eval + [TEST] * n_eval
        for e, role in zip((group[i] for i in rng.permutation(len(group))), roles, strict=True):
            split[e.index] = role
    kept = sorted((e for e in episodes if e.index in split), key=lambda e: e.index)
    return kept, [split[e.index] for e in kept], dict(left_out)


def design(episodes: list[Episode], step: int, seed: int) -> Design:
    """The samples of every analysis at `step` frames per gap step, drawn from `seed`."""
    if step < 1:
        raise ValueError(f"a gap step of {step} frames: it must be at least one frame")
    rng = np.random.default_rng(seed)
    kept, split, left_out = _split(episodes, step, rng)
    if not kept:
        raise ValueError(f"no task has {MIN_EPISODES_PER_TASK} episodes of at least {min_length(step)} frames "
                         f"(5 gap steps of {step} frames and 2 anchors)")
    pairs, transitions = [], []
    delta = DELTA_STEPS * step
    for position, e in enumerate(kept):
        for future in np.sort(rng.choice(np.arange(e.start + delta, e.start + e.length), ANCHORS_PER_EPISODE,
                                         replace=False)):
            pairs += [(position, k, future - k * step, future) for k in range(GAP_STEPS)]
        starts = np.arange(e.start, e.start + e.length - delta)
        for t in np.sort(rng.choice(starts, min(TRANSITIONS_PER_EPISODE, len(starts)), replace=False)):
            transitions.append((position, t))
    pair, transition = np.array(pairs, dtype=np.int64), np.array(transitions, dtype=np.int64)
    return Design(step=step, episodes=kept, split=np.array(split), pair_episode=pair[:, 0], pair_gap=pair[:, 1],
                  pair_current=pair[:, 2], pair_future=pair[:, 3], transition_episode=transition[:, 0],
                  transition_start=transition[:, 1], left_out=left_out)


def step_keeping_half(episodes: list[Episode]) -> int:
    """The longest gap step that keeps half of the episodes: what to suggest when a step keeps none."""
    lengths = sorted(e.length for e in episodes)
    return max(0, (lengths[len(lengths) // 2] - ANCHORS_PER_EPISODE) // DELTA_STEPS) if lengths else 0
