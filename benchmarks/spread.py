"""How the benchmarks print repeated measurements: the median, then the range."""

import statistics


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.3g} ({min(values):.3g}-{max(values):.3g})"
