"""JEPA-WAM as a LeRobot policy plugin. LeRobot imports this package on every CLI call (its name
starts with `lerobot_policy_`), so it only registers the configs: the policy `jepa_wam` and the env
`jepawam_fetch`. Model and simulator code load on demand."""

from .configuration_jepawam import JepaWamConfig
from .sim.config import JepaWamFetchEnvConfig

__all__ = ["JepaWamConfig", "JepaWamFetchEnvConfig"]
