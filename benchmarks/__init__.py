"""The benchmarks and the drivers of the docs' tables, each run from the repository root as
`python -m benchmarks.<name>`; they import each other as this package's modules."""
