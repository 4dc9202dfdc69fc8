"""A node paused by SIGSTOP (a debugger, a job control stop, a stalled host) answers again
after SIGCONT: RustDDS's event loops used to end on the interrupted wait (EINTR), leaving a
process that ran on but never spoke DDS again."""

import signal
import time

from conftest import Harness, demo_frames


def test_a_node_stopped_and_continued_answers_again(start_node, harness):
    node = start_node()
    h = harness()
    h.wait_matched()
    h.instruct()
    frame = demo_frames()[0]
    assert h.send_and_wait(Harness.image(frame, time.time_ns())) is not None
    node.proc.send_signal(signal.SIGSTOP)
    time.sleep(1.0)
    node.proc.send_signal(signal.SIGCONT)
    assert h.send_and_wait(Harness.image(frame, time.time_ns()), timeout=15.0) is not None
    assert h.reset().success, "~/reset answers after the pause"
    assert node.alive()
    assert "poll failed" not in node.text() and "Failed in waiting of poll" not in node.text(), node.text()
