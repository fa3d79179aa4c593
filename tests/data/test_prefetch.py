import _thread
import gc
import signal
import threading
import time

import pytest
import torch

from torchrl_riskworld.data import Prefetcher, prefetch_calls


def _wait_until(condition, seconds: float = 5.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_items_in_order_and_exhaustion():
    batches = Prefetcher(iter(range(10)), depth=3)
    assert list(batches) == list(range(10))
    assert next(batches, "done") == "done"
    assert not batches.alive


def test_queue_is_bounded():
    built = []

    def items():
        for i in range(100):
            built.append(i)
            yield i

    with Prefetcher(items(), depth=2) as batches:
        assert next(batches) == 0
        time.sleep(0.3)
        # one taken, two waiting in the queue, at most one more built and blocked on the full queue
        assert len(built) <= 4


def test_worker_exception_is_raised_in_the_caller_at_its_item():
    def items():
        yield 1
        yield 2
        raise ValueError("bad window")

    batches = Prefetcher(items())
    assert next(batches) == 1
    assert next(batches) == 2
    with pytest.raises(ValueError, match="bad window"):
        next(batches)
    assert next(batches, "done") == "done"


def test_close_stops_an_endless_iterable():
    batches = prefetch_calls(lambda: time.sleep(0.01) or 1, depth=2)
    assert next(batches) == 1
    batches.close()
    assert not batches.alive
    assert next(batches, "done") == "done"


def test_with_block_stops_the_worker_on_an_error_in_the_body():
    with pytest.raises(RuntimeError, match="in the body"):
        with prefetch_calls(lambda: 1) as batches:
            next(batches)
            raise RuntimeError("in the body")
    assert not batches.alive


def test_garbage_collection_stops_the_worker():
    batches = prefetch_calls(lambda: 1, depth=2)
    next(batches)
    thread = batches._thread
    del batches
    gc.collect()
    assert _wait_until(lambda: not thread.is_alive())


@pytest.fixture
def python_sigint():
    """Python's own Ctrl-C handler for the test: TorchRL's memmap storages, built by earlier tests, install a
    process-wide SIGINT handler that deletes them and re-sends the signal, and then the interrupt may land
    after the call it was meant for."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.usefixtures("python_sigint")
def test_keyboard_interrupt_while_waiting_stops_the_worker():
    started, release = threading.Event(), threading.Event()

    def slow():  # holds its batch for 2 s (or until released): next() is still waiting when Ctrl-C comes
        started.set()
        release.wait(2)
        return 1

    batches = prefetch_calls(slow, depth=1)
    started.wait(5)
    timer = threading.Timer(0.1, _thread.interrupt_main)  # Ctrl-C in the main thread, waiting in next()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            next(batches)
    finally:
        timer.join()
        release.set()
    assert _wait_until(lambda: not batches.alive)


def test_depth_must_be_positive():
    with pytest.raises(ValueError, match="depth"):
        Prefetcher(range(3), depth=0)


def _anchor_storage(frames: int = 60):
    # A frame storage with the bookkeeping WindowSampler reads: clips of 6 frames.
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage

    from torchrl_riskworld.data.frame_storage import INFO_CLIP_LENGTH, INFO_CLIP_START, INFO_FRAME_INDEX

    storage = LazyTensorStorage(frames)
    index = torch.arange(frames)
    storage.set(
        range(frames),
        TensorDict(
            {
                INFO_FRAME_INDEX: index % 6,
                INFO_CLIP_LENGTH: torch.full((frames,), 6),
                INFO_CLIP_START: index // 6 * 6,
            },
            [frames],
        ),
    )
    return storage


def test_prefetch_calls_draws_exactly_count_batches_where_torchrls_prefetch_draws_ahead():
    # Why training prefetches with prefetch_calls (the module's docstring): after S batches the sampler's
    # generator is where S draws in series leave it; a TorchRL buffer with prefetch=N has drawn N more.
    from torchrl.data import TensorDictReplayBuffer

    from torchrl_riskworld.data import WindowSampler

    steps, depth = 5, 2

    def buffer(prefetch):
        return TensorDictReplayBuffer(
            storage=_anchor_storage(), sampler=WindowSampler(2, 2, seed=0), batch_size=4, prefetch=prefetch
        )

    series = buffer(None)
    expected = [series.sample()["index"] for _ in range(steps)]
    ours = buffer(None)
    with prefetch_calls(ours.sample, depth=depth, count=steps) as batches:
        assert all(torch.equal(batch["index"], want) for batch, want in zip(batches, expected, strict=True))
    assert torch.equal(ours.sampler.generator.get_state(), series.sampler.generator.get_state())

    torchrls = buffer(depth)
    assert all(torch.equal(torchrls.sample()["index"], want) for want in expected)
    torchrls.synchronize()  # let the batches it drew ahead finish
    assert not torch.equal(torchrls.sampler.generator.get_state(), series.sampler.generator.get_state())
    for _ in range(depth):  # the generator is `depth` batches ahead: the next batches were drawn already
        series.sample()
    assert torch.equal(torchrls.sampler.generator.get_state(), series.sampler.generator.get_state())
    torchrls.shutdown()
