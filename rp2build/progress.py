"""Progress bars of the stages: ``tqdm`` where the stage runs in this process, counts sent home from pool workers.

The stages import :class:`tqdm` from here (``from rp2build.progress import tqdm``) and use it as tqdm's own
class. In a pool worker the runner calls :func:`relay_to` once (its initializer): from then on a bar draws
nothing and sends its increments to the queue, where the parent adds them to its own frame bar; with
``relay_to(None)`` (a Dask worker) they are dropped. Nothing is patched: the class decides at construction.

Convention: errors and warnings go to stderr (``tqdm.write(..., file=sys.stderr)``), bars to stderr (tqdm's
default), results to stdout.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from tqdm.auto import tqdm as _tqdm

_OFF = object()  # no relay: bars draw as usual
_relay: Any = _OFF  # a queue (worker of a local pool), None (discard) or _OFF


def relay_to(queue: Any) -> None:
    """Send the increments of every bar made from now on in this process to ``queue`` (None: drop them)."""
    global _relay
    _relay = queue


class tqdm(_tqdm):  # noqa: N801 - tqdm's name, so that the stages read as with tqdm itself
    """``tqdm.auto.tqdm``, or, in a pool worker (:func:`relay_to`), a bar that draws nothing and relays counts."""

    def __init__(self, iterable: Any = None, *args: Any, **kwargs: Any):
        self._relay = _relay
        if self._relay is not _OFF:
            kwargs["disable"] = True
        super().__init__(iterable, *args, **kwargs)

    def __iter__(self) -> Iterator[Any]:
        if self._relay is _OFF:
            yield from super().__iter__()
            return
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n: float = 1) -> bool | None:
        if self._relay is _OFF:
            return super().update(n)
        if self._relay is not None and n:
            with contextlib.suppress(Exception):  # the parent went away: progress is not worth an error
                self._relay.put(n)
        return None
