"""The one family of errors a user can cause. The CLI maps each to one stderr line.

Library code raises these (never ``assert`` for user input, never ``print``); ``cli.app.main``
turns them into ``error: <where>: <what>`` and exit code 2.
"""

from __future__ import annotations

from pathlib import Path


class GevrmError(Exception):
    """Base class: something the user can fix. ``str(e)`` is the one line we show."""

    exit_code = 2


class DatasetFormatError(GevrmError):
    """A file or folder is not what the reader expects (wrong keys, shapes, version, corrupt bytes)."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class UnsafePickleError(DatasetFormatError):
    """A pickle tried to import something other than plain data."""


class ConfigError(GevrmError):
    """A recipe or command-line value is invalid."""

    def __init__(self, field: str, value: object, problem: str) -> None:
        self.field, self.value, self.problem = field, value, problem
        super().__init__(f"{field}={value!r}: {problem}")


class MissingWeightsError(GevrmError):
    """Pretrained weights that are not on disk. Names the file, the folders searched and the URL."""

    def __init__(
        self, name: str, searched: list[str] | None = None, url: str | None = None, sha256: str | None = None
    ) -> None:
        self.name, self.searched, self.url, self.sha256 = name, searched or [], url, sha256
        msg = f"{name}: weights not found"
        if self.searched:
            msg += " (searched: " + ", ".join(self.searched) + ")"
        if url:
            msg += f"; download it from {url}"
            if sha256:
                msg += f" (sha256 {sha256[:12]}…)"
            msg += " and pass its folder with --weights-dir, or add --download"
        super().__init__(msg)


class MissingPackageError(GevrmError):
    """An optional dependency is not installed."""

    def __init__(self, package: str, hint: str | None = None) -> None:
        self.package = package
        super().__init__(
            f"{package}: required but not installed; install it with: {hint or f'pip install {package}'}"
        )


class MissingObservationError(GevrmError, ValueError):
    """An observation lacks an input the policy reads (a camera the env does not render): every chain
    would fail the same way, so evaluation stops with this one line instead of counting failures."""


def require_package(module: str, pip_name: str | None = None):
    """Import ``module`` or raise a one-line MissingPackageError naming the pip package."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingPackageError(pip_name or module) from e
