"""pi05 at toy size (`testing.tiny.tiny_pi05`) for the rest of the process that imports this package: a LeRobot CLI
run by a test gets it with `--tiny_pi05.discover_packages_path=tiny_pi05_backbones`, which no checkpoint records."""

from lerobot_policy_jepawam.testing.tiny import tiny_pi05

_patch = tiny_pi05()  # held: once collected, the generator would undo the patch
_patch.__enter__()
