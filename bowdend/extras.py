"""The optional dependencies (pyproject's extras), asked for where a command needs one.

Why: ``pip install bowdend`` is the lean core a rig PC runs the loop with; scipy, matplotlib,
the Foxglove SDK, rich and pyarrow come with ``bowdend[analysis]``, ``[live]``, ``[watch]``,
``[parquet]`` (or ``[all]``). A command that needs one of them says which, in one line, and
exits 2 before it does anything (``bowdend: identify needs scipy: pip install
'bowdend[analysis]'``), instead of a ModuleNotFoundError traceback halfway through.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from bowdend.errors import UsageError

__all__ = ["DISTRIBUTIONS", "available", "check", "message", "require"]

# import name (top level) -> the distribution pip installs it from, where the two differ
DISTRIBUTIONS = {"foxglove": "foxglove-sdk", "yaml": "pyyaml", "can": "python-can"}


def _top(module: str) -> str:
    return module.partition(".")[0]


def message(module: str, extra: str, what: str) -> str:
    """The one line: ``<what> needs <distribution>: pip install 'bowdend[<extra>]'``."""
    dist = DISTRIBUTIONS.get(_top(module), _top(module))
    return f"{what} needs {dist}: pip install 'bowdend[{extra}]'"


def require(module: str, extra: str, what: str) -> ModuleType:
    """``module`` imported, or a UsageError naming the extra that installs it. The top-level
    package is imported first, so a half-present package (its parent gone) is missing too."""
    try:
        importlib.import_module(_top(module))
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        line = message(module, extra, what)
        missing = _top(exc.name or "")
        if missing and missing != _top(module):       # the package is there, one of its own is not
            line += f" ({_top(module)} is installed but its dependency {missing} is missing)"
        raise UsageError(line) from None


def available(module: str) -> bool:
    """Whether ``module`` can be imported, without importing it (for a module only a helper
    process imports: the check is made in the parent, before the process starts)."""
    try:
        return importlib.util.find_spec(_top(module)) is not None and \
            (module == _top(module) or importlib.util.find_spec(module) is not None)
    except (ImportError, ValueError):       # a parent that is None in sys.modules, or no __spec__
        return False


def check(module: str, extra: str, what: str) -> None:
    """:func:`require` without the import (see :func:`available`)."""
    if not available(module):
        raise UsageError(message(module, extra, what))
