"""The two statistics the evaluation reports share (`jepawam-robustness`, the benchmarks): the Wilson 95 % interval
of a success rate, and the exact McNemar test of two conditions met by the same episodes."""

import math


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (95 % at z = 1.96) of `successes` in `n` trials, as fractions."""
    centre, spread = successes + z * z / 2, z * math.sqrt(successes * (n - successes) / n + z * z / 4)
    return (centre - spread) / (n + z * z), (centre + spread) / (n + z * z)


def mcnemar(a: list[bool], b: list[bool]) -> tuple[int, int, float]:
    """The same episodes under two conditions -> those only `a` solves, those only `b` solves, and the exact two-sided
    McNemar p: how surprising a split this uneven is if either condition were as likely to be the one that succeeds."""
    only_a = sum(x and not y for x, y in zip(a, b, strict=True))
    only_b = sum(y and not x for x, y in zip(a, b, strict=True))
    n = only_a + only_b
    p = min(1.0, 2 * sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2**n) if n else 1.0
    return only_a, only_b, p
