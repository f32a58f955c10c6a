"""Option help read from a config dataclass's field docstrings, so each option's text is written once.

A field's doc is the string literal under it (``chains: int = 1000`` then ``\"\"\"Chains of 5 …\"\"\"``);
``field_help(EvalConfig, "chains")`` returns it on one line for ``typer.Option(help=…)``.
"""

from __future__ import annotations

import ast
import functools
import inspect
import itertools
import textwrap


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` for the annotated fields of ``cls`` that carry one, whitespace collapsed."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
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


def field_help(cls: type, name: str) -> str:
    """The doc of field ``name`` of ``cls``; a KeyError names a field without one (caught by the tests)."""
    docs = field_docs(cls)
    if name not in docs:
        raise KeyError(f"{cls.__name__}.{name} has no docstring to use as option help")
    return docs[name]
