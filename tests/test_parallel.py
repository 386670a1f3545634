"""The tile pool (parallel.run_tiles, over run_items): every tile exactly once, tiles really run at the same time on
several workers, and an exception stops the other workers and reaches the caller."""
import threading
import time

import pytest

from warp_sshao.runtime import parallel


@pytest.fixture
def threads():
    def set_to(n):
        parallel.set_threads(n)

    yield set_to
    parallel.set_threads(None)


def recorder():
    """A tile function that records (tile index, begin, end, thread name) of every call."""
    seen, lock = [], threading.Lock()

    def fn(k, b, e):
        with lock:
            seen.append((k, b, e, threading.current_thread().name))

    return fn, seen


@pytest.mark.parametrize("n_threads, n, per_thread", [(1, 100, 8), (2, 37, 8), (3, 1000, 8), (2, 5, 8), (4, 3, 1)])
def test_every_tile_once(threads, n_threads, n, per_thread):
    threads(n_threads)
    fn, seen = recorder()
    parallel.run_tiles(fn, n, "cpu", per_thread=per_thread)
    seen.sort()
    assert [k for k, *_ in seen] == list(range(len(seen)))
    assert seen[0][1] == 0 and seen[-1][2] == n
    assert all(seen[i][2] == seen[i + 1][1] for i in range(len(seen) - 1))  # contiguous, no overlap
    if per_thread == 1:
        assert len(seen) == min(n, n_threads)  # one equal tile per worker
    else:
        assert min(n, n_threads) <= len(seen) <= 4 * n_threads * per_thread


def test_tiles_run_concurrently(threads):
    # two tiles meet at a barrier: only possible if two workers hold a tile at the same time
    threads(2)
    barrier = threading.Barrier(2, timeout=20)
    names = set()

    def fn(k, b, e):
        names.add(threading.current_thread().name)
        barrier.wait()

    parallel.run_tiles(fn, 2, "cpu")
    assert len(names) == 2 and threading.current_thread().name not in names


def test_an_error_stops_the_other_workers(threads):
    threads(2)
    done = []

    def fn(k, b, e):
        if k == 1:  # usually the second worker's first tile, while the first waits on tile 0
            raise ValueError("tile 1 failed")
        time.sleep(0.01)
        done.append(k)

    with pytest.raises(ValueError, match="tile 1 failed"):
        parallel.run_tiles(fn, 64, "cpu", per_thread=32)
    assert len(done) < 63  # the other worker quit after its tile instead of draining all 64


@pytest.mark.parametrize("n_threads, max_tiles, fewest", [(2, 1, 1), (2, 3, 2), (2, 5, 2), (3, 2, 2), (2, 100, 2)])
def test_max_tiles_caps_small_work(threads, n_threads, max_tiles, fewest):
    # small work takes at most max_tiles tiles, and at least one per worker where each can have one;
    # a single tile runs in the calling thread
    threads(n_threads)
    fn, seen = recorder()
    parallel.run_tiles(fn, 1000, "cpu", per_thread=8, max_tiles=max_tiles)
    names = [name for *_, name in seen]
    assert fewest <= len(names) <= max_tiles
    if fewest == 1:
        assert names == [threading.current_thread().name]

@pytest.mark.parametrize("n, workers, smallest", [(720, 2, 12), (1000, 2, 200), (37, 3, 1), (5, 2, 3), (16384, 16, 40)])
def test_guided_split_shrinks_to_the_smallest_tile(n, workers, smallest):
    tiles = parallel.guided_split(n, workers, smallest)
    assert tiles[0][0] == 0 and tiles[-1][1] == n
    assert all(tiles[i][1] == tiles[i + 1][0] for i in range(len(tiles) - 1))
    sizes = [e - b for b, e in tiles]
    assert sizes[0] == max(min(n, smallest), -(-n // (2 * workers)))  # 1/(2 workers) of all of it
    assert all(a >= b for a, b in zip(sizes[:-2], sizes[1:-1]))  # non-increasing (the tail may join)
    assert min(sizes) >= min(n, smallest) / 2 and len(tiles) <= -(-n // smallest)
    if n >= 8 * workers * smallest:
        assert sizes[-2] <= 2 * smallest  # the last tiles are small: the workers finish together
