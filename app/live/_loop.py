"""A worker thread's loop: batches of work until told to stop and nothing is left."""

from __future__ import annotations

import threading
from typing import Callable, TypeVar

T = TypeVar("T")


def serve(take: Callable[[], list[T]], step: Callable[[list[T]], None], stopping: threading.Event, *,
          idle: Callable[[], None] | None = None) -> None:
    """``step`` every batch ``take`` gives, until ``stopping`` is set and ``take`` gives none; ``idle`` (a wait for
    work, where ``take`` does not wait itself) after an empty batch."""
    while True:
        batch = take()
        if batch:
            step(batch)
        elif stopping.is_set():
            return
        elif idle is not None:
            idle()
