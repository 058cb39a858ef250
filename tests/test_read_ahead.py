"""Frames read ahead in a thread: in order, failures raised at their frame, bounded, stopped when closed."""

import threading
import time

from taichi_remix.io.read_ahead import read_ahead


def test_results_come_in_order_and_a_failed_read_raises_at_its_index():
    def read(i):
        if i == 3:
            raise OSError(f"frame {i} unreadable")
        return i * i

    got = []
    for i, result in enumerate(read_ahead(read, range(6))):
        try:
            got.append(result())
        except OSError as e:
            got.append(str(e))
    assert got == [0, 1, 4, "frame 3 unreadable", 16, 25]


def test_reads_stay_a_bounded_number_ahead_and_closing_stops_the_thread():
    started = []

    def read(i):
        started.append(i)
        return i

    def readers() -> int:
        return sum(t.name == "taichi-remix-reader" for t in threading.enumerate())

    before = readers()
    frames = read_ahead(read, range(1000), ahead=2)
    assert next(frames)() == 0
    time.sleep(0.3)  # the reader runs ahead as far as it may: the one handed out, two queued, one waiting
    assert len(started) <= 4
    frames.close()
    assert readers() <= before  # its thread has ended
    assert len(started) <= 5


def test_the_next_frame_is_read_while_the_consumer_works_on_this_one():
    next_read = {i: threading.Event() for i in range(5)}

    def read(i):
        next_read[i].set()
        return i

    for result in read_ahead(read, range(5)):
        i = result()
        if i < 4:
            assert next_read[i + 1].wait(timeout=10)  # frame i + 1 is read before the consumer is done with i
