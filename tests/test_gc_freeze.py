"""Start-up objects frozen out of the garbage collector's walks (a full collection took
64-68 ms in the measurement process), and new garbage still collected."""

from __future__ import annotations

import gc
import weakref

from drivers.gc_freeze import freeze_startup_objects, thaw


class _Cycle:
    def __init__(self) -> None:
        self.me = self  # only the cyclic collector can free it


def test_frozen_objects_stay_out_of_collections_and_new_cycles_are_collected() -> None:
    old = _Cycle()
    old_ref = weakref.ref(old)
    try:
        frozen = freeze_startup_objects()
        assert frozen == gc.get_freeze_count() > 1000  # the imports' objects at least
        del old
        gc.collect()
        assert old_ref() is not None  # frozen: not walked, so not freed (as documented)
        new = _Cycle()
        new_ref = weakref.ref(new)
        del new
        gc.collect()
        assert new_ref() is None  # garbage made after the freeze is collected
    finally:
        thaw()
    assert gc.get_freeze_count() == 0
    gc.collect()
    assert old_ref() is None  # thawed: collected again
