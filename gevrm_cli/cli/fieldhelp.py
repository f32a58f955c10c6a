"""Option help read from a config dataclass's field docstrings, so each option's text is written once.

A field's doc is the string literal under it (``chains: int = 1000`` then ``\"\"\"Chains of 5 …\"\"\"``);
``field_help(EvalConfig, "chains")`` returns it on one line for ``typer.Option(help=…)``;
``field_help("gevrm_cli.train.vae:VAETrainConfig", "data")`` reads the class from its module's source
without importing the module (the training stages import torch, and ``gevrm --help`` should not).
"""

from __future__ import annotations

import ast
import functools
import importlib.util
import inspect
import itertools
import textwrap
from pathlib import Path


def _body_docs(body: list[ast.stmt]) -> dict[str, str]:
    """``{field: docstring}`` of a class body's annotated fields that carry one, whitespace collapsed."""
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` for the annotated fields of ``cls`` that carry one, whitespace collapsed."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    return _body_docs(tree.body[0].body)  # type: ignore[attr-defined]


@functools.cache
def source_field_docs(ref: str) -> dict[str, str]:
    """:func:`field_docs` of ``"package.module:Class"``, parsed from the module file without importing it."""
    module, _, name = ref.partition(":")
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise KeyError(f"{module}: no such module to read option help from")
    tree = ast.parse(Path(spec.origin).read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == name:
            return _body_docs(node.body)
    raise KeyError(f"{module} has no class {name} to read option help from")


def field_help(cls: type | str, name: str) -> str:
    """The doc of field ``name`` of ``cls`` (a class or ``"module:Class"``); a KeyError names a field
    without one (caught by the tests)."""
    docs = source_field_docs(cls) if isinstance(cls, str) else field_docs(cls)
    if name not in docs:
        label = cls if isinstance(cls, str) else cls.__name__
        raise KeyError(f"{label}.{name} has no docstring to use as option help")
    return docs[name]
