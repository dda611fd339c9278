"""``stop_group``: the leader gets SIGTERM and time to exit, what it leaves behind SIGKILL."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from service.commands._process import stop_group

# A leader that exits on SIGTERM (Python's default) after starting a member of its group that
# writes down any SIGTERM it gets and would otherwise outlive it.
LEADER = """
import subprocess, sys
member = subprocess.Popen([sys.executable, "-c", {member!r}])
print(member.pid, flush=True)
member.wait()
"""
MEMBER = """
import signal, time
def note(*_):
    open({flag!r}, "w").write("TERM")
signal.signal(signal.SIGTERM, note)
open({ready!r}, "w").write("ready")
while True:
    time.sleep(0.1)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is gone for our purpose (its parent, the leader, is dead too).
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_the_leader_alone_is_terminated_and_its_group_killed(tmp_path: Path) -> None:
    flag, ready = tmp_path / "member-got-sigterm", tmp_path / "member-ready"
    code = LEADER.format(member=MEMBER.format(flag=str(flag), ready=str(ready)))
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
    assert p.stdout is not None
    member = int(p.stdout.readline())
    deadline = time.monotonic() + 30
    while not ready.exists() and time.monotonic() < deadline:  # its handler is in place
        time.sleep(0.05)
    t0 = time.monotonic()
    stop_group(p, grace_s=10)
    assert p.returncode == -15  # the leader's own SIGTERM
    assert time.monotonic() - t0 < 5, "waited for the grace period: the leader was not told"
    deadline = time.monotonic() + 5
    while _alive(member) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(member), "the member outlived the group's SIGKILL"
    assert not flag.exists(), "the member got the leader's SIGTERM"


def test_a_leader_that_ignores_sigterm_is_killed_after_the_grace_period() -> None:
    p = subprocess.Popen([sys.executable, "-c", "import signal, time\n"
                          "signal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint(1, flush=True)\n"
                          "time.sleep(60)"], stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "1"
    t0 = time.monotonic()
    stop_group(p, grace_s=1)
    assert p.returncode == -9
    assert 0.9 < time.monotonic() - t0 < 6


def test_an_exited_process_is_left_alone() -> None:
    p = subprocess.Popen([sys.executable, "-c", "pass"], start_new_session=True)
    p.wait()
    stop_group(p)
    assert p.returncode == 0
