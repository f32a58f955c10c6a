"""Help pages that read like any other CLI's: boolean flags render as flags.

Typer 0.2x's rich help prints a type beside every option, flags included (``--paired <bool>``),
which reads as if the flag took a value; its plain-text help already leaves flags bare. Flags and
counters get no type column here; options that take a value keep theirs (``--workers <int>``).
"""

from __future__ import annotations

from typing import Any

try:
    from typer.core import TyperOption
except ImportError:  # pragma: no cover - older typer keeps click's rendering, which is fine
    TyperOption = None  # type: ignore[assignment,misc]


def install() -> None:
    """Patch once per process; a no-op where typer has no ``display_type_rich``."""
    if TyperOption is None or getattr(TyperOption, "_gevrm_bare_flags", False):
        return
    original = getattr(TyperOption, "display_type_rich", None)
    if original is None:  # pragma: no cover - other typer versions
        return

    def display_type_rich(self: Any, ctx: Any) -> str | None:
        if getattr(self, "is_flag", False) or getattr(self, "count", False):
            return None
        return original(self, ctx)

    TyperOption.display_type_rich = display_type_rich
    TyperOption._gevrm_bare_flags = True
