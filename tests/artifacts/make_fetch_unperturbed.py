"""Unperturbed Fetch observations (pixels and state, a few steps per task), so a test can show that leaving the
perturbation options off changes no observation.

`fetch_unperturbed_digests.json` holds their sha256 digests, written before the perturbation options existed;
`fetch_unperturbed.npz` holds the observations themselves, recorded later and checked here against those digests,
so the test can compare renders with the one-level tolerance that another CPU's rasteriser needs.

    PYTHONPATH=src python tests/artifacts/make_fetch_unperturbed.py   # rewrites fetch_unperturbed.npz
"""

import hashlib
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
DIGESTS, OUT = HERE / "fetch_unperturbed_digests.json", HERE / "fetch_unperturbed.npz"
VIEWS = ("front", "side")


def observations() -> dict[str, np.ndarray]:
    """Per task: `{task}/{view}`, `/state` and `/instruction` at reset and 3 steps, `/render` after a 4th."""
    from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv
    from lerobot_policy_jepawam.sim.tasks import TASKS

    result = {}
    for task in TASKS:
        env = FetchLanguageEnv(task, image_size=32)
        steps = []
        obs, info = env.reset(seed=7)
        for step in range(4):
            steps.append((obs, info["task"]))
            obs, _, _, _, info = env.step(np.array([0.5, -0.3, 0.2 * step, 1.0 - step]))
        assert tuple(steps[0][0]["pixels"]) == VIEWS
        for view in VIEWS:
            result[f"{task}/{view}"] = np.stack([o["pixels"][view] for o, _ in steps])
        result[f"{task}/state"] = np.stack([o["agent_pos"] for o, _ in steps])
        result[f"{task}/instruction"] = np.array([text for _, text in steps])
        result[f"{task}/render"] = env.render()
        env.close()
    return result


def digest(recorded: dict[str, np.ndarray], task: str) -> str:
    """The sha256 that `fetch_unperturbed_digests.json` recorded, in the byte order it was recorded in."""
    sha = hashlib.sha256()
    for step, instruction in enumerate(recorded[f"{task}/instruction"]):
        for view in VIEWS:
            sha.update(recorded[f"{task}/{view}"][step].tobytes())
        sha.update(recorded[f"{task}/state"][step].tobytes())
        sha.update(str(instruction).encode())
    sha.update(recorded[f"{task}/render"].tobytes())
    return sha.hexdigest()


if __name__ == "__main__":
    result = observations()
    expected = json.loads(DIGESTS.read_text())["digests"]
    # Recorded only where this machine renders bit for bit what the digests saw before perturbations existed.
    assert {task: digest(result, task) for task in expected} == expected, "these observations are not the digests'"
    np.savez_compressed(OUT, **result)
    print(f"{OUT}: {len(result)} arrays, {OUT.stat().st_size / 1e3:.0f} kB")
