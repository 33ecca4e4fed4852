"""Flag spellings that 0.1.0's `jepawam-demos` took before its flags were LeRobot's (draccus'), as they are read
now: `--no-video` is `--video=false`. Can go in 0.2.0, whose documented commands spell the flags LeRobot's way."""

RESPELT = {"--no-video": "--video=false"}


def respell(args: list[str]) -> list[str]:
    """`args` with each 0.1.0 spelling replaced by the flag it meant."""
    return [RESPELT.get(arg, arg) for arg in args]
