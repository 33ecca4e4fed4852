"""`lerobot-train`, killed as SIGKILL would kill it (no cleanup, no exception) halfway through writing the weights of
its JEPAWAM_KILL_AT_SAVE-th checkpoint."""

import os
import sys

from lerobot.policies import pretrained

KILL_AT = int(os.environ["JEPAWAM_KILL_AT_SAVE"])
_save = pretrained.save_model_as_safetensor
_saves = 0


def save_then_die(model, filename, *args, **kwargs):
    global _saves
    _saves += 1
    _save(model, filename, *args, **kwargs)
    if _saves == KILL_AT:
        with open(filename, "r+b") as f:
            f.truncate(os.path.getsize(filename) // 2)
        os._exit(137)


pretrained.save_model_as_safetensor = save_then_die

if __name__ == "__main__":
    from lerobot.scripts.lerobot_train import main

    sys.exit(main())
