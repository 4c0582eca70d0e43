"""The estimator's kernels on a cold numba cache: half compiled in a second process
(rigd.measure.kernels), with numba's own cache; two small kernel modules stand in for the
estimator's (whose cold compile takes a minute)."""

from __future__ import annotations

import importlib
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from rigd.measure import kernels

_MODULE = '''
import numba
import numpy as np


@numba.njit(cache=True)
def total(a):
    s = 0.0
    for v in a:
        s += v * {factor}
    return s


def warm_up():
    total(np.ones(3))
'''


def _module(dir_: Path, name: str, factor: float = 2.0) -> ModuleType:
    (dir_ / f"{name}.py").write_text(textwrap.dedent(_MODULE.format(factor=factor)))
    sys.modules.pop(name, None)
    return importlib.import_module(name)


@pytest.fixture
def kernel_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A directory of kernel modules, importable here and in the helper process."""
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    yield tmp_path
    for name in ("kw_here", "kw_aside"):
        sys.modules.pop(name, None)


def test_a_cold_cache_is_filled_by_the_helper_and_loaded_here(kernel_dir: Path) -> None:
    here, aside = _module(kernel_dir, "kw_here"), _module(kernel_dir, "kw_aside")
    assert kernels._cache_is_cold((aside,))
    kernels.warm_in_two((here,), (aside,))
    # the helper compiled `aside` into the cache, and this process loaded it from there;
    # `here` was compiled here (nothing to load)
    assert sum(aside.total.stats.cache_hits.values()) == 1
    assert sum(here.total.stats.cache_misses.values()) == 1
    assert not kernels._cache_is_cold((here, aside))
    assert aside.total(np.ones(4)) == here.total(np.ones(4)) == 8.0


def test_a_stale_cache_counts_as_cold(kernel_dir: Path) -> None:
    """numba's own check: the cache of an edited source does not load."""
    _module(kernel_dir, "kw_aside").warm_up()
    assert not kernels._cache_is_cold((_module(kernel_dir, "kw_aside"),))
    edited = _module(kernel_dir, "kw_aside", factor=2.25)
    assert kernels._cache_is_cold((edited,))


def test_a_failed_helper_leaves_the_work_to_this_process(
        kernel_dir: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(kernels, "_HELPER_CODE", "raise SystemExit(3)")
    here, aside = _module(kernel_dir, "kw_here"), _module(kernel_dir, "kw_aside")
    kernels.warm_in_two((here,), (aside,))
    assert "failed (exit code 3)" in caplog.text
    assert sum(aside.total.stats.cache_misses.values()) == 1  # compiled here
    assert not kernels._cache_is_cold((aside,))
