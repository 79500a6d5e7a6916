"""The tab's drawing thread runs tasks in order, collapses pending tasks of one key to the
latest, and survives a failing task."""

import threading

from app.ui.painter import Painter


def test_order_coalescing_and_errors():
    errors, ran = [], []
    painter = Painter("test", errors.append)
    gate = threading.Event()
    painter.post("block", gate.wait)
    painter.post("a", lambda: ran.append("a1"))
    painter.post("frame", lambda: ran.append("f1"))
    painter.post("b", lambda: ran.append("b"))
    painter.post("frame", lambda: ran.append("f2"))  # replaces f1, keeps its place
    painter.post("bad", lambda: 1 / 0)
    painter.post("c", lambda: ran.append("c"))
    gate.set()
    assert painter.idle(timeout=5.0)
    assert ran == ["a1", "f2", "b", "c"]
    assert len(errors) == 1 and isinstance(errors[0], ZeroDivisionError)
    painter.close()
    painter.post("late", lambda: ran.append("late"))
    assert painter.idle(timeout=5.0)
    assert ran == ["a1", "f2", "b", "c"]
