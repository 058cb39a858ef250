"""The run profile: nested sections per thread, (other) rows, the table and the CSV."""

import threading
import time

from taichi_remix.profiling import Profile


def test_sections_nest_per_thread_and_parents_get_an_other_row():
    p = Profile()
    with p.section("tracking"):
        with p.section("score"):
            time.sleep(0.02)
        with p.section("score"):
            time.sleep(0.02)
        time.sleep(0.03)  # the update rule: untimed, so it shows as (other)

    def worker():
        with p.section("mapping"):
            with p.section("forward"):
                time.sleep(0.01)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    rows = {name: (calls, s) for name, calls, s in p.rows()}
    assert rows["tracking/score"][0] == 2 and 0.035 < rows["tracking/score"][1] < 0.2
    assert 0.025 < rows["tracking/(other)"][1] < rows["tracking"][1]
    assert "mapping/forward" in rows and "forward" not in rows  # the worker's stack is its own
    names = [name for name, _, _ in p.rows()]
    assert names.index("tracking") < names.index("tracking/score") < names.index("tracking/(other)")
    table = p.table(frames=2)
    assert "(other)" in table and "ms/frame" in table.splitlines()[0]
    assert p.csv().splitlines()[0] == "section,calls,total_s,ms_per_call"
    p.reset()
    assert p.rows() == []
