"""The throughput bench's bookkeeping: what it leaves out of the robot's time, and the machine-speed probe."""
import time

import numpy as np

from eval.bench.bench_throughput import TimedFrames, window_edges, windows


class SlowStream:
    """Frames that take 20 ms to 'render'."""

    def frame(self, i):
        time.sleep(0.02)
        return i


def test_render_and_probe_time_are_left_out_of_the_robot_time():
    probe_calls = []

    def probe():
        probe_calls.append(1)
        time.sleep(0.05)
        return 7.0

    timed = TimedFrames(SlowStream(), 6, probe, probe_at=[0, 3])
    for _ in timed:
        time.sleep(0.01)   # the robot's own work on a frame
    sec = timed.seconds_per_frame()
    assert len(sec) == 5 and len(probe_calls) == 2 and timed.probe_ms == {0: 7.0, 3: 7.0}
    assert np.all(sec > 0.008) and np.all(sec < 0.028)   # ~10 ms each: neither the 20 ms render nor the 50 ms probe


def test_windows_carry_the_probe_at_their_edges():
    assert window_edges([100, 300, 999], 100) == [0, 100, 200, 300, 899, 999]
    sec = np.r_[np.full(100, 0.05), np.full(100, 0.1)]
    w = windows(sec, [100, 200], 100, {0: 10.0, 100: 12.0, 200: 20.0})
    assert [round(x["ms_per_frame"], 6) for x in w] == [50.0, 100.0]
    assert [x["probe_ms"] for x in w] == [11.0, 16.0]
    assert "probe_ms" not in windows(sec, [100], 100)[0]
