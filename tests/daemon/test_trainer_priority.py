"""The trainer child yields the CPUs to the recorder even though it runs in its own session."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from edge_omen.daemon.service import lower_priority


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="kernel without scheduler autogroups")
def test_the_trainers_session_group_gets_the_niceness_too():
    base = os.getpriority(os.PRIO_PROCESS, 0)
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                            preexec_fn=lambda: lower_priority(7), start_new_session=True)
    try:
        group = Path(f"/proc/{proc.pid}/autogroup").read_text().split()
        assert group[-2:] == ["nice", "7"]  # the group's weight, against every other session's
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) == min(19, base + 7)
    finally:
        proc.kill()
        proc.wait()
