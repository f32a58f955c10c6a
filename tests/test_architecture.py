"""House-style rules that are cheap to check mechanically (style.md §6.2, §6.3)."""

from __future__ import annotations

import ast
from pathlib import Path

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
