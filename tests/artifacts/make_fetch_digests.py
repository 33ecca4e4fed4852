"""Digests of unperturbed Fetch observations (pixels and state, a few steps per task), written before the
perturbation options existed, so a test can show that leaving them off changes no observation bit.

    PYTHONPATH=src python tests/artifacts/make_fetch_digests.py   # rewrites fetch_unperturbed_digests.json
"""

import hashlib
import json
from pathlib import Path

import numpy as np

OUT = Path(__file__).with_name("fetch_unperturbed_digests.json")


def digests() -> dict[str, str]:
    from lerobot_policy_jepawam.sim.fetch_env import TASKS, FetchLanguageEnv

    result = {}
    for task in TASKS:
        env = FetchLanguageEnv(task, image_size=32)
        sha = hashlib.sha256()
        obs, info = env.reset(seed=7)
        for step in range(4):
            for image in obs["pixels"].values():
                sha.update(image.tobytes())
            sha.update(obs["agent_pos"].tobytes())
            sha.update(info["task"].encode())
            obs, _, _, _, info = env.step(np.array([0.5, -0.3, 0.2 * step, 1.0 - step]))
        sha.update(env.render().tobytes())
        result[task] = sha.hexdigest()
        env.close()
    return result


if __name__ == "__main__":
    result = digests()  # first: the env module picks the headless GL backend before mujoco loads

    import mujoco

    OUT.write_text(json.dumps({"mujoco": mujoco.__version__, "digests": result}, indent=2) + "\n")
    print(OUT.read_text())
