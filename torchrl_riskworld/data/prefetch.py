"""A background-thread prefetcher: the next batches are built while the caller computes on this one.

:class:`Prefetcher` wraps any iterable (a generator of window batches, say) and runs it in one
worker thread that keeps up to ``depth`` items in a bounded queue. The worker's exception is
raised in the caller at the item where it occurred; ``close()``, leaving a ``with`` block, garbage
collection and a KeyboardInterrupt in the caller all stop the worker.

Why training's ``--prefetch`` uses this and not TorchRL's ``ReplayBuffer(prefetch=N)``, which works on
``ClipDataset``'s buffer as well: training promises that prefetching changes no weight and no checkpointed
sampler state (``tests/experiments/test_train_args.py``), and ``ReplayBuffer(prefetch=N)`` keeps neither
promise (torchrl 0.15, ``replay_buffers/base.py`` ``sample``):

- **It draws past the end.** After each ``sample()`` it refills its queue to N batches, bounded only by the
  sampler's ``_remaining_batches`` (endless for a with-replacement sampler such as ``WindowSampler``), so
  after an epoch's S steps the sampler's generator has made S + N draws. The checkpoint's sampler state is
  then N batches ahead of the weights, and a run resumed from it sees other windows than the run that went
  on. TorchRL keeps the drawn batches by pickling its queue (``prefetch.pkl``), which this project never
  loads. :func:`prefetch_calls` makes exactly ``count`` draws.
- **Its draws have no fixed order.** It runs N worker threads (``ThreadPoolExecutor(max_workers=N)``), and
  which one reaches the sampler first is up to the scheduler: 300 batches of the same seed came in another
  order than in series in each of three runs with N = 4 (in none of twenty with N = 2: a race, not a
  rule), and the optimiser then sees other batches at each step. :class:`Prefetcher` has one worker,
  whatever ``depth``: the items come in the order of the iterable.

``tests/data/test_prefetch.py`` checks the first point on the installed torchrl (the second is a race,
which no fast test can show every time).

Examples:
    >>> with Prefetcher(range(4), depth=2) as batches:
    ...     list(batches)
    [0, 1, 2, 3]
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

__all__ = ["Prefetcher", "prefetch_calls"]

T = TypeVar("T")

_POLL_S = 0.1  # how often a worker blocked on a full queue looks whether it was told to stop


class _End:
    """The worker's last queue item: the iterable was exhausted, or it raised ``error``."""

    def __init__(self, error: BaseException | None = None):
        self.error = error


def _work(iterable: Iterable, items: queue.Queue, stop: threading.Event) -> None:
    # The worker's loop. It holds no reference to the Prefetcher, so that dropping the Prefetcher frees it.
    end = _End()
    try:
        for item in iterable:
            while not stop.is_set():
                try:
                    items.put(item, timeout=_POLL_S)
                    break
                except queue.Full:
                    continue
            if stop.is_set():
                return
    except BaseException as error:  # noqa: BLE001 (re-raised in the caller)
        end = _End(error)
    while not stop.is_set():
        try:
            items.put(end, timeout=_POLL_S)
            return
        except queue.Full:
            continue


class Prefetcher(Iterator[T], Generic[T]):
    """Iterate ``iterable`` in a background thread, ``depth`` items ahead of the caller.

    Args:
        iterable: what to iterate; it runs in the worker thread (its items are built there).
        depth: at most this many items wait in the queue (>= 1): the memory held ahead.
        name: the worker thread's name.

    The worker is a daemon thread (it never keeps the interpreter alive). :meth:`close` tells it to
    stop, drops the waiting items and waits for it (up to ``timeout`` s); the iterable's current
    item is finished first, so an endless iterable stops at its next item.
    """

    def __init__(self, iterable: Iterable[T], depth: int = 2, name: str = "prefetch"):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self._items: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(
            target=_work, args=(iter(iterable), self._items, self._stop), name=name, daemon=True
        )
        self._thread.start()

    def __iter__(self) -> Prefetcher[T]:
        return self

    def __next__(self) -> T:
        if self._done:
            raise StopIteration
        try:
            item = self._items.get()
        except BaseException:  # KeyboardInterrupt while waiting: stop the worker, then let it propagate
            self.close()
            raise
        if isinstance(item, _End):
            self._done = True
            self._thread.join()
            if item.error is not None:
                raise item.error
            raise StopIteration
        return item

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker and drop what it prefetched; later ``next()`` calls raise StopIteration."""
        self._done = True
        self._stop.set()
        while True:  # unblock a worker waiting on a full queue
            try:
                self._items.get_nowait()
            except queue.Empty:
                break
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        """Whether the worker thread still runs."""
        return self._thread.is_alive()

    def __enter__(self) -> Prefetcher[T]:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __del__(self) -> None:
        if hasattr(self, "_thread"):  # not when __init__ failed before starting it
            self.close(timeout=0.5)


def prefetch_calls(fn: Callable[[], T], depth: int = 2, count: int | None = None) -> Prefetcher[T]:
    """A :class:`Prefetcher` of ``fn()`` called again and again (``count`` times, or without end).

    Examples:
        >>> from itertools import count
        >>> numbers = count()
        >>> with prefetch_calls(lambda: next(numbers), count=3) as calls:
        ...     list(calls)
        [0, 1, 2]
    """

    def calls() -> Iterator[T]:
        done = 0
        while count is None or done < count:
            yield fn()
            done += 1

    return Prefetcher(calls(), depth=depth, name="prefetch_calls")
