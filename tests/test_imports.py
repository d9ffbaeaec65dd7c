"""The package's import structure, measured from the source (every import statement, function-level
ones included): no import circles, and the lower floors of the data flow do not reach up into
training."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def _module(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the aqf modules it imports (``from aqf.a import b`` counts ``aqf.a.b`` when that is a module)."""
    mods = {_module(p): p for p in SRC.rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                targets = [resolve(a.name) for a in node.names if a.name.startswith("aqf")]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("aqf"):
                targets = [resolve(f"{node.module}.{a.name}") for a in node.names]
            else:
                continue
            graph[m] |= {t for t in targets if t and t != m}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    graph = import_graph()
    assert len(graph) > 100
    assert cycles(graph) == []


def test_serving_and_evaluation_do_not_import_training():
    graph = import_graph()
    bad = sorted(
        f"{m} -> {t}"
        for m, ts in graph.items()
        if m.startswith(("aqf.serve", "aqf.eval"))
        for t in ts
        if t.startswith("aqf.train")
    )
    assert bad == []


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_packages_import_the_whole_config_only_to_load_it():
    """Converting and comparing configs needs aqf.typed_config (a leaf), not aqf.config, which
    composes every section; aqf.config is imported for loading (presets, AQFConfig) only."""
    loading = {"load_config", "AQFConfig", "config_dir", "list_presets", "packaged_path", "resolve_preset"}
    bad = []
    for p in SRC.rglob("*.py"):
        if p.name in ("config.py", "typed_config.py"):
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "aqf.config":
                bad += [f"{_module(p)}: {a.name}" for a in node.names if a.name not in loading]
    assert bad == []


def test_shared_helpers_are_leaves():
    """The helpers every package uses (errors, atomic files, run folders, typed configs, figures)
    import no package: a package that writes a figure or a run record depends on nothing else."""
    graph = import_graph()
    leaves = {"aqf.errors", "aqf.io", "aqf.run_folder", "aqf.typed_config", "aqf.plotting"}
    bad = {m: sorted(graph[m] - leaves) for m in leaves if graph[m] - leaves}
    assert bad == {}
    users = {m for m, ts in graph.items() if "aqf.plotting" in ts}
    assert {"aqf.eval.figures", "aqf.analysis.report", "aqf.reproduce.report_figures"} <= users
