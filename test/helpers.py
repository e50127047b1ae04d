"""Small ROS-free helpers shared by the tests: decoded messages as builtins, bench scripts as modules."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / 'bench'


def plain(obj: Any) -> Any:
    """A decoded message as nested builtins, for rosbags dataclasses and mcap_ros2 objects."""
    if isinstance(obj, np.ndarray):
        return [plain(x) for x in obj.tolist()]
    if isinstance(obj, (list, tuple)):
        return [plain(x) for x in obj]
    if isinstance(obj, (bool, int, float, str, bytes)) or obj is None:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    names = getattr(obj, '__slots__', None) or list(getattr(obj, '__dataclass_fields__'))
    # ROS 2 field names are lower case; rosbags also lists constants (upper case) and __msgtype__
    return {n: plain(getattr(obj, n)) for n in names if n.islower() and not n.startswith('__')}


def load_bench_script(name: str) -> ModuleType:
    """Import ``bench/<name>.py`` as module ``name`` (registered, so its dataclasses resolve)."""
    spec = importlib.util.spec_from_file_location(name, BENCH / f'{name}.py')
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
