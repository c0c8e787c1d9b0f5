"""The cyclic garbage collector in a long-running server.

A full collection walks every container object the process holds, and it holds the
GIL while it does: the event loop and every request wait for it. After the imports
(numpy, scipy, OpenCV, SQLAlchemy, FastAPI) and the index load a server holds about
115,000 such objects, and one full collection took 28-37 ms on an idle core. Under
``bench/latency.py`` (both cores busy) an ad-hoc loop-lag probe saw the event loop stall
for 76-90 ms about once every 20 s, and ``/health`` then answered in up to 96 ms.

Almost all of those objects live as long as the server, so ``freeze_startup_objects``
moves them into the permanent generation once startup is done, and the collector stops
walking them; ``thaw`` puts them back at shutdown (tests start many apps in one process).
Frozen objects are still freed by reference counting when they are dropped. Only a
frozen object caught in a reference cycle would stay until shutdown, and a serving index
has none: one loaded from the 1528-image ie-tower-dev map, frozen, was freed as soon as
its last reference went (an ad-hoc weakref check), so a retrain's swap frees the old one.
"""

from __future__ import annotations

import gc

__all__ = ["freeze_startup_objects", "thaw"]


def freeze_startup_objects() -> int:
    """Collect once, then exempt every live object from later collections. Returns how
    many objects are frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def thaw() -> None:
    """Return the frozen objects to the oldest generation."""
    gc.unfreeze()
