"""The package's shape: every module short enough to read in one sitting, and no two modules that import each other,
directly or round a loop, counting the imports made inside functions (a lazy import is still a dependency)."""

import ast
from pathlib import Path

import lerobot_policy_jepawam

PACKAGE = Path(lerobot_policy_jepawam.__file__).parent
MAX_LINES = 400


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def own_imports(path: Path, modules: set[str]) -> set[str]:
    """The package's modules that `path` imports anywhere in its body."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            continue
        found |= {name for name in names if name in modules}
    return found


def import_graph() -> dict[str, set[str]]:
    paths = {module_name(path): path for path in PACKAGE.rglob("*.py")}
    return {name: own_imports(path, set(paths)) - {name} for name, path in paths.items()}


def first_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    done, path = set(), []

    def visit(node: str) -> list[str] | None:
        if node in path:
            return path[path.index(node):] + [node]
        if node in done:
            return None
        path.append(node)
        for successor in sorted(graph[node]):
            if cycle := visit(successor):
                return cycle
        path.pop()
        done.add(node)
        return None

    return next((cycle for node in sorted(graph) if (cycle := visit(node))), None)


def test_no_module_is_over_400_lines():
    long = {module_name(p): n for p in PACKAGE.rglob("*.py") if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long


def test_the_cycle_finder_finds_a_loop_through_a_lazy_import():
    assert first_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert first_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circle_in_the_package():
    graph = import_graph()
    assert "lerobot_policy_jepawam.sim.tasks" in graph["lerobot_policy_jepawam.sim.fetch_env"]  # the graph is read
    assert first_cycle(graph) is None


def test_only_the_console_scripts_import_the_console_scripts():
    """cli/ is the top floor: every other room is importable without it, and nothing below it reaches up."""
    cli = "lerobot_policy_jepawam.cli"
    graph = import_graph()
    assert "lerobot_policy_jepawam.cli.common" in graph["lerobot_policy_jepawam.cli.cache"]  # the graph is read
    upward = {module: sorted(i for i in imports if i == cli or i.startswith(cli + "."))
              for module, imports in graph.items() if module != cli and not module.startswith(cli + ".")}
    assert not {module: imports for module, imports in upward.items() if imports}


def test_every_console_script_lives_in_cli():
    import tomllib

    scripts = tomllib.loads((PACKAGE.parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    assert {name: target for name, target in scripts.items()
            if not target.startswith("lerobot_policy_jepawam.cli.")} == {}
