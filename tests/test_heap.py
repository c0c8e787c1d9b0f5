"""app.heap: the objects alive after startup are left out of garbage collection while serving."""

from __future__ import annotations

import gc
import weakref

from app.heap import freeze_startup_objects, thaw


def test_freeze_exempts_live_objects_and_thaw_returns_them() -> None:
    kept = [[i] for i in range(1000)]  # containers the collector would walk
    try:
        frozen = freeze_startup_objects()
        assert frozen == gc.get_freeze_count() >= len(kept)
    finally:
        thaw()
    assert gc.get_freeze_count() == 0


def test_the_server_freezes_at_startup_and_thaws_at_shutdown(settings_factory, make_client) -> None:
    assert gc.get_freeze_count() == 0
    with make_client(settings_factory()) as client:
        assert gc.get_freeze_count() > 0
        assert client.get("/health").status_code == 200
    assert gc.get_freeze_count() == 0


def test_freeze_collects_the_garbage_first() -> None:
    # Garbage in a reference cycle at startup would otherwise be frozen and kept until shutdown.
    class Node:
        pass

    enabled = gc.isenabled()
    gc.disable()  # no automatic collection may free the cycle for us
    try:
        node = Node()
        node.self = node  # type: ignore[attr-defined]
        gone = weakref.ref(node)
        del node
        try:
            freeze_startup_objects()
            assert gone() is None
        finally:
            thaw()
    finally:
        if enabled:
            gc.enable()
