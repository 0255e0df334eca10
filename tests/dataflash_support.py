"""The DataFlash log writer of ``recordings/make_dataflash.py`` for tests (``recordings/`` is not
a package, so it is loaded from its file, once)."""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path
from types import ModuleType

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


@functools.cache
def dataflash_maker() -> ModuleType:
    """``recordings/make_dataflash.py`` as a module: ``write_log``, ``DataFlashWriter``, ``COMPASSES`` …"""
    spec = importlib.util.spec_from_file_location("make_dataflash", RECORDINGS / "make_dataflash.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
