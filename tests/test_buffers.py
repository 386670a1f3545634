"""The frame-buffer pool: a buffer is handed out again only once nothing outside the pool holds it."""
import numpy as np
import warp as wp

from warp_sshao.runtime import buffers


def test_held_buffers_are_never_shared():
    a = buffers.empty((3, 5), float, "cpu")
    b = buffers.empty((3, 5), float, "cpu")
    assert a is not b and a.ptr != b.ptr
    view = b.reshape((15,))  # a view keeps its buffer alive
    del b
    c = buffers.empty((3, 5), float, "cpu")
    assert c is not a and c.ptr != view.ptr


def test_released_buffers_come_back():
    a = buffers.empty((7, 2), wp.vec3, "cpu")
    ptr = a.ptr
    a.fill_(wp.vec3(1.0, 2.0, 3.0))
    del a
    b = buffers.empty((7, 2), wp.vec3, "cpu")
    assert b.ptr == ptr  # recycled, contents as the last user left them
    assert np.all(b.numpy() == [1.0, 2.0, 3.0])


def test_shape_and_dtype_are_part_of_the_key():
    a = buffers.empty((4, 4), float, "cpu")
    ptr = a.ptr
    del a
    assert buffers.empty((4, 4), wp.int32, "cpu").ptr != ptr
    assert buffers.empty((2, 8), float, "cpu").ptr != ptr


def test_pool_keeps_at_most_its_budget_of_released_buffers(monkeypatch):
    buffers.clear()
    monkeypatch.setattr(buffers, "POOL_BYTES", 1000)
    in_use = [buffers.empty((50, 10), float, "cpu") for _ in range(3)]  # 6000 bytes held: never let go

    def idle():
        return [a for lst in buffers._POOL.values() for a in lst if not any(a is b for b in in_use)]

    buffers.empty((10, 10), float, "cpu")  # released at once: 400 + 440 bytes, within the budget
    buffers.empty((11, 10), float, "cpu")
    assert sorted(a.capacity for a in idle()) == [400, 440]  # held buffers do not count against it
    for n in range(12, 20):
        buffers.empty((n, 10), float, "cpu")
    assert sum(a.capacity for a in idle()) <= 1000 + 19 * 10 * 4  # the budget, plus the newest
    assert all(any(a is b for lst in buffers._POOL.values() for b in lst) for a in in_use)
    buffers.clear()
