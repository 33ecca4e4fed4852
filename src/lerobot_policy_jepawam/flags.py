"""How the package's configs read on a command line, the `jepawam-*` scripts' (cli/) and the env configs that
LeRobot's own CLIs parse (sim/) alike."""

from dataclasses import field


def switch():
    """A bool field that a bare `--name` sets, as `--name=true` does."""
    return field(default=False, metadata={"custom_args": {"nargs": "?", "const": "true"}})
