"""What a state-only regressor does with the privileged state, under LeRobot 0.6.1's statistics and under ours.

    jepawam-demos --env.task=push --num_episodes=300 --env.image_size=16 --video=false --env.privileged_state --root=DIR
    PYTHONPATH=src python -m benchmarks.state_baseline --root=DIR --episodes=30   # --task=pick_place likewise

A 2-layer MLP (256 wide, Adam, 3,000 steps of 256 frames) maps the normalised 16-D state (the block's and the
target's true positions appended) to the normalised action, fitted on nine episodes in ten; the tenth are held
out. It is rolled out on `--task` for `--episodes` seeds from 1000, with and without the clamp of the state to
[-1, 1]. A ridge fit on the same frames (what `jepawam-fit-check` uses) is reported beside it. The block and the
target are constant within an episode, which is where LeRobot's per-episode averages collapse.
"""

import argparse
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_jepawam.cli.fit_check import ridge_fit, ridge_predict
from lerobot_policy_jepawam.data.statistics import global_statistics, lerobot_statistics, normalise, read_frames
from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv
from lerobot_policy_jepawam.sim.tasks import TASK_NAMES


def inputs(state: np.ndarray, stats: dict, clamp: bool) -> np.ndarray:
    x = normalise(state, stats)
    return np.clip(x, -1.0, 1.0) if clamp else x


def fit_mlp(x: np.ndarray, y: np.ndarray, steps: int = 3000) -> torch.nn.Module:
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, y.shape[1]))
    optimizer = torch.optim.Adam(net.parameters(), 1e-3)
    xt, yt = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    for _ in range(steps):
        idx = torch.randint(len(xt), (256,))
        loss = ((net(xt[idx]) - yt[idx]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return net


def successes(net: torch.nn.Module, stats: dict, clamp: bool, task: str, episodes: int) -> int:
    env = FetchLanguageEnv(task, image_size=16, privileged_state=True)
    wins = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=1000 + i)
        for _ in range(env._max_episode_steps):
            # float32, as the dataset stores it and LeRobot's env loop hands it over: push's target height is
            # constant (q01 == q99, divided by 1e-8), so float64 rounding alone would move it by ~1.
            x = inputs(obs["agent_pos"][None].astype(np.float32), stats[OBS_STATE], clamp)
            with torch.no_grad():
                a = net(torch.tensor(x, dtype=torch.float32)).numpy()[0]
            q01, q99 = stats[ACTION]["q01"], stats[ACTION]["q99"]
            obs, _, success, truncated, _ = env.step((a + 1) / 2 * (q99 - q01) + q01)
            if success or truncated:
                break
        wins += bool(success)
    env.close()
    return wins


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--task", default="push", choices=TASK_NAMES, help="the task the demonstrations are of")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    meta = LeRobotDatasetMetadata(f"local/{args.task}_privileged", root=args.root)
    frames = read_frames(args.root, meta.features, [OBS_STATE, ACTION, "episode_index"])
    test = frames["episode_index"][:, 0] % 10 == 9
    print(f"{meta.total_episodes} episodes, {meta.total_frames} frames, {test.sum()} held out")
    for name, stats in (("LeRobot 0.6.1", lerobot_statistics(args.root, [OBS_STATE, ACTION])),
                        ("global", global_statistics(args.root, meta.features).stats)):
        y = normalise(frames[ACTION], stats[ACTION])
        for clamp in (False, True):
            x = inputs(frames[OBS_STATE], stats[OBS_STATE], clamp)
            ridge = np.mean((ridge_predict(ridge_fit(x[~test], y[~test]), x[test]) - y[test]) ** 2)
            net = fit_mlp(x[~test], y[~test])
            with torch.no_grad():
                mlp = np.mean((net(torch.tensor(x[test], dtype=torch.float32)).numpy() - y[test]) ** 2)
            wins = successes(net, stats, clamp, args.task, args.episodes)
            print(f"{name:13s} clamp={clamp!s:5s} largest |state| {np.abs(x).max():8.3g}  held-out MSE: mean action "
                  f"{np.mean((y[~test].mean(0) - y[test]) ** 2):.3f}, ridge {ridge:.3f}, MLP {mlp:.3g}  "
                  f"| MLP {args.task} {wins}/{args.episodes}")


if __name__ == "__main__":
    main()
