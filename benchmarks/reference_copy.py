"""Load an old copy of a module from a file, to compare or time it against the current one.

The identity benchmarks (extraction_identity.py, icp_identity.py) take a saved copy of the code
before a change (e.g. ``git show REV:src/lineslam/frontend/icp.py > /tmp/old_icp.py``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType


def load_module_copy(path: Path, name: str) -> ModuleType:
    """The module in ``path``, imported under ``name`` (so it does not shadow the current one)."""
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{path}: not a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
