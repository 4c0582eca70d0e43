"""The measurement's numba kernels, compiled (or loaded from numba's cache) before the first
frame, on a cold cache in two processes.

Loaded from the cache they take ~2 s; compiled, on a machine's first start (an empty
cache: a fresh install, a new numba), 45 s on the quiet 2-core VM (67 s busy): the
measurement process's start, the README's first command and the test suite's first
estimator wait for it. The
modules do not call each other's kernels across the split below, so on a cold cache a
second Python process compiles half of them into the cache meanwhile, and this one then
loads them: 45 -> 27 s on the VM (47 s of CPU in the two). (A subprocess, not
multiprocessing: the measurement process is a daemonic child, which may not have children
of its own.) Should the helper fail, this process compiles what it left, as before.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
from types import ModuleType
from typing import Any

import numba

from rigd.measure import (
    _agglomerate,
    _dense_kernels,
    _homography_lsq,
    _line_kernels,
    _motion_kernels,
)

log = logging.getLogger(__name__)

# The cold compile of each (the VM, s): dense 23, line 11 | agglomerate 5, lsq 12, motion
# 16 (motion inlines lsq's helpers: the two stay together).
_HERE: tuple[ModuleType, ...] = (_agglomerate, _homography_lsq, _motion_kernels)
_ASIDE: tuple[ModuleType, ...] = (_dense_kernels, _line_kernels)
# the helper: `python -c _HELPER_CODE module...` warms the modules named
_HELPER_CODE = "import importlib, sys\nfor n in sys.argv[1:]: importlib.import_module(n).warm_up()"

_lock = threading.Lock()
_warmed = False


def warm_up() -> None:
    """Compile or load every kernel the estimator calls (once per process)."""
    global _warmed
    with _lock:
        if not _warmed:
            warm_in_two(_HERE, _ASIDE)
            _warmed = True


def warm_in_two(here: tuple[ModuleType, ...], aside: tuple[ModuleType, ...]) -> None:
    """Each module's `warm_up()`; if the cache is cold for `aside`, those are compiled in a
    second process meanwhile and then loaded here from the cache."""
    helper = _start_helper(aside) if _cache_is_cold(aside) else None
    for module in here:
        module.warm_up()
    if helper is not None:
        try:
            code = helper.wait()
        except BaseException:
            helper.kill()
            raise
        if code != 0:
            log.warning("compiling kernels in a second process failed (exit code %s): "
                        "compiling them here", code)
    for module in aside:
        module.warm_up()  # loaded from the cache the helper filled (or compiled)


def _start_helper(modules: tuple[ModuleType, ...]) -> subprocess.Popen[bytes] | None:
    try:
        return subprocess.Popen([sys.executable, "-c", _HELPER_CODE,
                                 *(m.__name__ for m in modules)], stdin=subprocess.DEVNULL)
    except OSError as err:
        log.warning("cannot start a second process to compile kernels in (%s): "
                    "compiling them here", err)
        return None


def _cache_is_cold(modules: tuple[ModuleType, ...]) -> bool:
    """Whether some kernel of `modules` has nothing in numba's cache for its current source
    (an index missing, or stale: numba's own check). Numba's cache API is internal: if it
    changes, the answer is "warm" and everything compiles here, as without the helper."""
    try:
        for module in modules:
            for obj in vars(module).values():
                if isinstance(obj, numba.core.registry.CPUDispatcher):
                    cache: Any = getattr(obj, "_cache")  # noqa: B009 - internal
                    if not getattr(cache, "_enabled", True):
                        continue
                    if not cache._cache_file._load_index():
                        return True
    except Exception:  # an internal API: never a reason to fail a start
        return False
    return False


__all__ = ["warm_in_two", "warm_up"]
