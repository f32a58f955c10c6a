"""House-style rules that are cheap to check mechanically (docs/conventions.md §2, §3, §9)."""

from __future__ import annotations

import ast
import re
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
    shared = {"gevrm_cli.cli.console", "gevrm_cli.cli.options", "gevrm_cli.cli.fieldhelp", "gevrm_cli.cli"}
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
#: (docs/conventions.md §1 aims at ~500; 450 leaves room to add a little before the file has to be split or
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
    "testing": SHARED | {"data", "models"},  # fake released checkpoints are written from the real modules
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


# --- Citations of documents (issue 25, item 4) ------------------------------------------------------
# A citation names a repo-relative .md file, optionally followed by sections: `docs/calvin.md §2.7`,
# `docs/metrics.md §4.2–4.3`, `docs/calvin.md §3.3, §3.9`, `docs/calvin.md §2.2/§2.4`. The file must be
# in the repository and every cited section must be a heading of it (`## 2.7 …`, `### 2.7. …`). Bare
# lettered ids after a file name (`bridge_policy.md B.2`) count as sections too, so they are checked.

ROOT = PKG.parent
_SEC = r"(?:[A-Z]\.)?\d+(?:\.\d+)*|[A-Z](?:\.\d+)+"  # 2, 2.7, A.4
_ONE = rf"(?:§[ \t]*(?:{_SEC})|[A-Z]\.\d+(?:\.\d+)*)"  # §2.7, or a bare lettered A.4
_SPAN = rf"{_ONE}(?:[ \t]*[-–][ \t]*(?:{_SEC}))?"  # §2.2–2.3
_CITATION = re.compile(
    r"(?<![\w./~-])(?P<path>(?:~|\.{1,2})?/?(?:[\w.-]+/)*[\w-][\w.-]*\.md)(?![\w/-])"
    # sections may follow on the next line of a docstring or comment; lists take , / and &
    rf"(?P<secs>(?:[ \t]*\n[ \t]*#?)?[ \t]*{_SPAN}(?:[ \t]*(?:,|/|and|&)[ \t]*{_SPAN})*)?"
)
_SEC_TOKEN = re.compile(_SEC)
_HEADING = re.compile(rf"^#{{1,6}}[ \t]+(?:Part[ \t]+)?§?(?P<id>{_SEC})(?=[.:)]?(?:[ \t]|$))", re.M)
#: Files the code writes, named in docstrings and strings: not citations. A placeholder folder such as
#: ``RUN/report.md`` or ``OUT/results.md`` may precede them.
OUTPUT_MD = {"report.md", "results.md", "profile.md"}


def _sections(doc: Path) -> set[str]:
    return {m["id"] for m in _HEADING.finditer(doc.read_text())}


def _citation_problems(text: str, root: Path = ROOT) -> list[str]:
    """One line per citation in ``text`` whose file is not in the repository under ``root`` or whose
    section is not a heading of that file."""
    problems = []
    for m in _CITATION.finditer(text):
        path, secs = m["path"], m["secs"] or ""
        parent, _, name = path.rpartition("/")
        if name in OUTPUT_MD and (not parent or parent.isupper()):
            continue
        cited = f"{path}{secs}".replace("\n", " ")
        doc = (root / path).resolve()
        if path.startswith(("/", "~")) or not doc.is_relative_to(root.resolve()) or not doc.is_file():
            problems.append(f"{cited}: {path} is not a file of the repository")
            continue
        missing = [s for s in _SEC_TOKEN.findall(secs) if s not in _sections(doc)]
        if missing:
            problems.append(f"{cited}: {path} has no section {', '.join(missing)}")
    return problems


def test_citation_check_catches_what_it_should() -> None:
    bad = [
        "see calvin.md §2.7",  # a bare name: not a repo-relative file
        "(bridge_policy.md B.2)",  # lettered section, file not at the root
        "docs/bridge_policy.md A.4",  # a bare lettered section is checked too: docs/ numbers them
        "../shared/reference/metrics.md §4.2",  # outside the repository
        "/work/shared/reference/calvin.md",  # absolute
        "docs/calvin.md §9.9",  # no such section
        "docs/calvin.md §2.2–9.3",  # second end of a range
        "docs/calvin.md §3.3, §9.9",  # second of a list
        "docs/calvin.md §2.2/§9.4",
        "# docs/calvin.md\n# §9.4",  # split across comment lines
        "docs/nothing.md",
    ]
    for text in bad:
        assert len(_citation_problems(text)) == 1, text
    good = "docs/calvin.md §2.7; docs/calvin.md §2.2–2.3, §3.9; RUN/report.md; results.md; datasets/teleop.md"
    assert _citation_problems(good) == []


def test_code_cites_only_documents_and_sections_that_exist() -> None:
    """Every ``*.md`` the package cites (comments, docstrings, strings) is a file of the repository, and
    each ``§`` section after it is a heading there (docs/ restates the reference notes)."""
    problems = [
        f"{p.relative_to(PKG)}: {problem}"
        for p in sorted(PKG.rglob("*.py"))
        for problem in _citation_problems(p.read_text())
    ]
    assert not problems, "\n".join(problems)


# --- Function size (issue 25, item 6) ----------------------------------------------------------------

#: A function (or method) longer than this carries `# size: <why>` on its `def` line or on the line
#: right above it (above its decorators, when it has some).
MAX_FUNCTION_LINES = 120


def _has_size_reason(line: str) -> bool:
    _, note, reason = line.partition(SIZE_NOTE)
    return bool(note) and bool(reason.strip())


def _long_functions(source: str) -> list[str]:
    """``name:line (N lines)`` for each function of ``source`` over MAX_FUNCTION_LINES without a reason."""
    lines = source.splitlines()
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        length = node.end_lineno - node.lineno + 1
        if length <= MAX_FUNCTION_LINES:
            continue
        first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
        above = lines[first - 2].strip() if first > 1 else ""
        def_line = lines[node.lineno - 1]
        if not (above.startswith(SIZE_NOTE) and _has_size_reason(above)) and not _has_size_reason(def_line):
            out.append(f"{node.name}:{node.lineno} ({length} lines)")
    return out


def test_function_size_check_catches_what_it_should() -> None:
    body = "    x = 1\n" * MAX_FUNCTION_LINES  # with the def line: one line too many
    assert _long_functions(f"def f():\n{body}") == [f"f:1 ({MAX_FUNCTION_LINES + 1} lines)"]
    assert _long_functions(f"def f():\n{body[10:]}") == []  # exactly MAX_FUNCTION_LINES
    assert _long_functions(f"# size: one table, kept whole\ndef f():\n{body}") == []
    assert _long_functions(f"def f():  # size: one table, kept whole\n{body}") == []
    assert _long_functions(f"# size: one table\n@decorator\n@other(1)\ndef f():\n{body}") == []
    assert len(_long_functions(f"@decorator\n# size: between decorators\ndef f():\n{body}")) == 1
    assert len(_long_functions(f"# size:\ndef f():\n{body}")) == 1  # a reason is required
    assert len(_long_functions(f"# size: far away\n\ndef f():\n{body}")) == 1
    nested = "class C:\n    async def m(self):\n" + "        x = 1\n" * MAX_FUNCTION_LINES
    assert _long_functions(nested) == [f"m:2 ({MAX_FUNCTION_LINES + 1} lines)"]


def test_long_functions_say_why() -> None:
    """A function over MAX_FUNCTION_LINES lines is split, or says why not in a `# size:` comment."""
    offenders = [
        f"{p.relative_to(PKG)}:{f}" for p in sorted(PKG.rglob("*.py")) for f in _long_functions(p.read_text())
    ]
    assert not offenders, f"split these or add a '{SIZE_NOTE} <why>' line above the def: {offenders}"
