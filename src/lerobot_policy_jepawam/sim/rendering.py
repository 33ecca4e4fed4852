"""How every simulator here renders on a machine without a display."""

import os


def headless() -> None:
    """EGL where no backend was chosen. MuJoCo reads the choice when it is imported, so this runs before that import
    (or before LeRobot's env, which chooses none, renders its first frame): without a display, MuJoCo's default
    (GLFW) makes no context (`gladLoadGL error`)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
