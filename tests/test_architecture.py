"""House-style rules that are cheap to check mechanically (style.md §6.2, §6.3)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "gevrm_cli"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def test_nothing_imports_the_cli() -> None:
    offenders = [
        str(p.relative_to(PKG))
        for p in PKG.rglob("*.py")
        if "cli" not in p.relative_to(PKG).parts[:1] and p.name != "__main__.py"
        for m in _imports(p)
        if m.startswith("gevrm_cli.cli")
    ]
    assert not offenders, f"stages must not import gevrm_cli.cli: {offenders}"


def test_models_do_no_io_or_training_imports() -> None:
    bad = ("gevrm_cli.train", "gevrm_cli.evaluation", "gevrm_cli.viz", "gevrm_cli.data.ingest", "h5py")
    offenders = [
        f"{p.name}: {m}" for p in (PKG / "models").glob("*.py") for m in _imports(p) if m.startswith(bad)
    ]
    assert not offenders, f"models must stay pure: {offenders}"


def test_one_command_never_imports_another() -> None:
    cli = PKG / "cli"
    shared = {"gevrm_cli.cli.console", "gevrm_cli.cli.options", "gevrm_cli.cli"}
    offenders = []
    for p in cli.glob("*.py"):
        if p.name == "app.py":
            continue
        for m in _imports(p):
            if m.startswith("gevrm_cli.cli") and m not in shared:
                offenders.append(f"{p.name}: {m}")
    assert not offenders, offenders


def test_no_plain_pickle_or_unsafe_torch_load() -> None:
    offenders = []
    for p in PKG.rglob("*.py"):
        text = p.read_text()
        if p.name != "safe_pickle.py" and ("pickle.load(" in text or "pickle.loads(" in text):
            offenders.append(f"{p.relative_to(PKG)}: pickle.load")
        for line in text.splitlines():
            if "torch.load(" in line and "weights_only=True" not in line and "def " not in line:
                offenders.append(f"{p.relative_to(PKG)}: {line.strip()}")
    assert not offenders, offenders


# --- The module graph (issue 14, item 7) -------------------------------------------------------------
# Every `import` counts, including the deferred ones inside functions and under `if TYPE_CHECKING:`:
# a deferred import hides a cycle from the interpreter but not from the reader who follows it.

#: A module longer than this needs a `# size: <why>` comment between its docstring and its imports
#: (style.md §6.1 aims at ~500; 450 leaves room to add a little before the file has to be split or
#: justified).
MAX_LINES = 450
SIZE_NOTE = "# size:"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py")}


def _targets(path: Path, modules: dict[str, Path]) -> set[str]:
    """The gevrm_cli modules `path` imports, each resolved to the deepest module file that exists."""
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            # `from gevrm_cli.data import schema` imports the module gevrm_cli.data.schema.
            subs = {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules}
            names |= subs or {base}
    out = set()
    for name in names:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if name.startswith("gevrm_cli") and name != me:
            out.add(name)
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _targets(path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                out.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_cycle_finder_finds_a_cycle_and_nothing_else() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles_between_modules() -> None:
    cycles = _cycles(_graph())
    assert not cycles, "import cycles (deferred imports count too): " + "; ".join(
        " <-> ".join(c) for c in cycles
    )


def _back_edges(src: str, banned: tuple[str, ...]) -> list[str]:
    return sorted(
        f"{m}: {t}" for m, ts in _graph().items() if m.startswith(src) for t in ts if t.startswith(banned)
    )


def test_models_import_neither_sim_nor_evaluation() -> None:
    offenders = _back_edges("gevrm_cli.models.", ("gevrm_cli.sim", "gevrm_cli.evaluation"))
    assert not offenders, f"models must not know the benchmark: {offenders}"


def test_evaluation_does_not_import_train() -> None:
    offenders = _back_edges("gevrm_cli.evaluation.", ("gevrm_cli.train",))
    assert not offenders, f"evaluation loads checkpoints through the policy factory, not train/: {offenders}"


def _header(lines: list[str]) -> list[str]:
    """The lines before the first import: the docstring and what stands between it and the imports."""
    first = next((i for i, ln in enumerate(lines) if ln.startswith(("import ", "from "))), len(lines))
    return lines[:first]


def test_long_modules_say_why() -> None:
    """A module over MAX_LINES lines carries `# size: <reason>` above its imports, or is split."""
    offenders = []
    for p in sorted(PKG.rglob("*.py")):
        lines = p.read_text().splitlines()
        if len(lines) > MAX_LINES and not any(ln.startswith(SIZE_NOTE) for ln in _header(lines)):
            offenders.append(f"{p.relative_to(PKG)} ({len(lines)} lines)")
    assert not offenders, f"split these or add a '{SIZE_NOTE} <why>' line above the imports: {offenders}"


def test_sample_datasets_stay_out_of_the_commands() -> None:
    """gevrm_cli.testing holds sample datasets for the tests and bench/ scripts, nothing a command runs."""
    offenders = [
        f"{m}: {t}"
        for m, ts in _graph().items()
        if not m.startswith("gevrm_cli.testing")
        for t in ts
        if t.startswith("gevrm_cli.testing")
    ]
    assert not offenders, offenders


# The README's Development map, as data: what each folder of gevrm_cli may import besides itself and
# the shared top-level modules. cli/ may import everything.
SHARED = {
    "gevrm_cli", "errors", "utils", "progress", "config", "task_table", "instructions", "checkpoint", "perturb",
    "locks", "children",
}  # fmt: skip
MAY_IMPORT: dict[str, set[str]] = {
    "models": {"errors", "utils", "task_table"},  # pure nn.Modules: no progress bars, no I/O layers
    "policies": SHARED | {"models", "data"},
    "sim": SHARED,
    "data": SHARED,
    "metrics": SHARED | {"data"},
    "viz": SHARED | {"data"},
    "testing": SHARED | {"data"},
    "train": SHARED | {"policies", "models", "data", "metrics"},
    "evaluation": SHARED | {"policies", "models", "sim", "data"},
    "demo": SHARED | {"evaluation"},  # runs gevrm commands as children; renders with evaluation.report
    **{name: SHARED for name in SHARED - {"gevrm_cli"}},
}


def _room(module: str) -> str:
    """The folder (or top-level module) of gevrm_cli a module lives in: gevrm_cli.data.ingest.x -> data."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "gevrm_cli"


def test_folders_import_only_what_the_readme_map_allows() -> None:
    offenders = sorted(
        f"{m}: {t}"
        for m, ts in _graph().items()
        if _room(m) in MAY_IMPORT
        for t in ts
        if _room(t) != _room(m) and _room(t) not in MAY_IMPORT[_room(m)]
    )
    assert not offenders, f"imports the README map does not allow: {offenders}"


def test_sample_datasets_stay_out_of_the_wheel() -> None:
    tomllib = pytest.importorskip("tomllib")
    from setuptools import find_packages

    find = tomllib.loads((PKG.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"][
        "find"
    ]
    shipped = set(find_packages(str(PKG.parent), include=find["include"], exclude=find.get("exclude", ())))
    every = {_module_name(p) for p in PKG.rglob("__init__.py")}
    assert shipped == every - {"gevrm_cli.testing"}
