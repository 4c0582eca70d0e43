"""Python's cyclic garbage collector, kept off the frame's deadline.

A full (generation 2) collection walks every tracked object of the process: after the
imports (OpenCV, numpy, numba, cantools, mcap, protobuf) that is ~110 000 objects, and
the walk holds the GIL. Measured in the measurement process on the 2-core VM: 64-68 ms,
about once in 20 s of a 100 Hz run; the frame updated meanwhile went out 88 ms late and
the five behind it unmeasured (OVERLOAD). Those objects live as long as the process, so
`freeze_startup_objects()` moves them to the permanent generation once start-up is done:
collections then walk only what was allocated since, and garbage is still collected.
A frozen object that becomes cyclic garbage later stays until `thaw()`: freeze only
once start-up is done, when what is alive is what the run keeps.
"""

from __future__ import annotations

import gc


def freeze_startup_objects() -> int:
    """Collect what start-up left as garbage, then exclude every object alive now from
    later collections. Returns the number of objects frozen (all of them so far)."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def thaw() -> None:
    """The frozen objects back under collection (a process that goes on after the work
    they served: a test process after a daemon's run, whose cycles would otherwise stay)."""
    gc.unfreeze()
