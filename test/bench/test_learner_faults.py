"""bench.learner_faults: the killer sends SIGKILL to the learner pid the diagnostics name, once per pid."""

from __future__ import annotations

import subprocess
import sys
import time

from bench.learner_faults import Killer


class _Diagnostics:
    """Stands in for the bench's Collector: the newest training status names ``pid``."""

    def __init__(self, pid):
        self.pid = pid

    def latest_training(self):
        return {"learner_pid": str(self.pid) if self.pid else ""}


def test_the_killer_kills_each_named_learner_once_and_stops_at_its_count():
    first = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    second = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    diag = _Diagnostics(first.pid)
    k = Killer(diag, kills=2, every=0.05)
    k.start()
    try:
        assert first.wait(10) == -9                 # SIGKILL, as a crash would be
        time.sleep(0.3)
        assert len(k.sent) == 1 and second.poll() is None   # the dead pid is not killed again
        diag.pid = second.pid                       # "restarted": a new pid on diagnostics
        assert second.wait(10) == -9
        time.sleep(0.2)
        assert [s["pid"] for s in k.sent] == [first.pid, second.pid]
    finally:
        k.stop()
        for p in (first, second):
            if p.poll() is None:
                p.kill()
                p.wait()


def test_no_learner_named_no_kill():
    k = Killer(_Diagnostics(None), kills=3, every=0.02)
    k.start()
    time.sleep(0.2)
    k.stop()
    assert k.sent == []
