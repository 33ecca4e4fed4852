"""JEPA-WAM as a LeRobot policy plugin. LeRobot imports this package on every CLI call (its name
starts with `lerobot_policy_`), so it only registers the configs: the policies `jepa_wam` and `pi05_jepa`
and the envs `jepawam_fetch` and `jepawam_metaworld`. Model and simulator code load on demand.

The processor modules are imported too: their registered steps must be known before a saved
pipeline (lerobot-eval, resume) is loaded, and it costs nothing more than the pi05 modules that
`lerobot.policies` imports anyway. So is the gripper step of policies imported from the authors' release.
LeRobot's LIBERO env is adapted to the offline LIBERO package, if installed, when LeRobot first imports it
(`libero_offline`). Nothing else of LeRobot changes for other policies: only a jepa_wam or pi05_jepa run reads an
action chunk from the action column alone (`delta_queries`, installed when their config is made; the values are the
same)."""

import warnings

# LeRobot 0.6.1 pins transformers < 5.6, so PEFT's deprecation notice for it is nothing a user can act on. In
# LeRobot's own CLIs PEFT is imported before this plugin; this quiets the notice in the package's own CLIs.
warnings.filterwarnings("ignore", message=r"Support for Transformers < 5\.6", category=FutureWarning)

# step_names registers the processor-step names that 0.1.0 saved.
from lerobot_policy_jepawam.compat import libero_offline, step_names  # noqa: F401
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig
from lerobot_policy_jepawam.policies.processor_steps import ClampStateStep, SplitFutureFramesStep
from lerobot_policy_jepawam.release.processor import ReleaseGripperStep
from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig
from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig

libero_offline.install()

__all__ = ["ClampStateStep", "JepaWamConfig", "JepaWamFetchEnvConfig", "JepaWamMetaworldEnvConfig", "PI05JepaConfig",
           "ReleaseGripperStep", "SplitFutureFramesStep"]
