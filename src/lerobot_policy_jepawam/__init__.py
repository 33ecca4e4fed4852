"""JEPA-WAM as a LeRobot policy plugin. LeRobot imports this package on every CLI call (its name
starts with `lerobot_policy_`), so it only registers the config; the model code loads on demand."""

from .configuration_jepawam import JepaWamConfig

__all__ = ["JepaWamConfig"]
