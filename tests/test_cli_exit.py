"""`cellctl run` ends when told to, even with a worker thread stuck in a call to a vanished device."""

from __future__ import annotations

import subprocess
import sys
import threading

from cellctl.cli import exit_despite_blocked_threads

STUCK_CHILD = """
import threading, sys
from cellctl.cli import exit_despite_blocked_threads
threading.Thread(target=threading.Event().wait, name="rtde_0").start()  # never returns, like a blocked ur_rtde call
raise SystemExit(exit_despite_blocked_threads(3, grace_s=0.2))
"""


def test_a_blocked_worker_thread_does_not_keep_the_process_alive() -> None:
    # Without the helper the interpreter would join the thread forever; the timeout only guards the test run.
    proc = subprocess.run([sys.executable, "-c", STUCK_CHILD], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3
    assert "rtde_0" in proc.stderr


def test_finished_threads_leave_the_exit_code_alone() -> None:
    done = threading.Event()
    t = threading.Thread(target=done.wait, name="short")
    t.start()
    done.set()
    assert exit_despite_blocked_threads(0, grace_s=5.0) == 0
    assert not t.is_alive()
