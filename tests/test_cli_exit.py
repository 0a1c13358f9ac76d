"""`cellctl run` ends when told to, even with a worker thread stuck in a call to a vanished device.

Both cases run in a child process: the helper ends the process it runs in when threads are left.
"""

from __future__ import annotations

import subprocess
import sys

STUCK_CHILD = """
import threading
from cellctl.cli import exit_despite_blocked_threads
threading.Thread(target=threading.Event().wait, name="rtde_0").start()  # never returns, like a blocked ur_rtde call
raise SystemExit(exit_despite_blocked_threads(3, grace_s=0.2))
"""

FINISHING_CHILD = """
import threading, time
from cellctl.cli import exit_despite_blocked_threads
threading.Thread(target=time.sleep, args=(0.3,), name="short").start()
rc = exit_despite_blocked_threads(4, grace_s=30.0)
print("returned", rc)
raise SystemExit(rc)
"""


def run_child(code: str) -> subprocess.CompletedProcess[str]:
    # The timeout only guards the test run: without the helper the first child would never end.
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_a_blocked_worker_thread_does_not_keep_the_process_alive() -> None:
    proc = run_child(STUCK_CHILD)
    assert proc.returncode == 3
    assert "rtde_0" in proc.stderr


def test_threads_that_finish_in_the_grace_time_are_waited_for() -> None:
    proc = run_child(FINISHING_CHILD)
    assert proc.returncode == 4
    assert "returned 4" in proc.stdout
    assert "still blocked" not in proc.stderr
