"""The ``stiffspring`` command with probes, for the study tests that wait on what a study does.

``python tests/study_probe.py study run ...`` runs :func:`stiffspring.cli.main` as ``python -m
stiffspring.cli`` does, and also writes one line on stdout at each event a test waits for (one
unbuffered write each, so the lines of the coordinator and its workers do not mix):

- ``stored <n>``: the coordinator has committed its n-th result of this run to the database;
- ``running <pid> <n>``: worker ``pid`` has taken its n-th point (it no longer waits for one);
- ``holding <pid>``: that process is about to stop itself (SIGSTOP), asked to by the environment:

  - ``STIFFSPRING_PROBE_HOLD_STORED=<n>``: the coordinator, right after its n-th result is
    committed: no other result is stored until it is continued (SIGCONT), and a signal sent to it
    meanwhile lands there;
  - ``STIFFSPRING_PROBE_HOLD_POINT=<n> <file>``: the first worker to take its n-th point, before it
    runs it, so that no result comes from it (it creates ``file``; later workers, such as the
    replacement of a killed one, find it and do not stop).

The workers are spawned processes that run this script again as their main module (multiprocessing
re-imports the parent's ``__main__`` file), so they are probed too. The probes call through to the
functions they wrap and change nothing else.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's stiffspring, not an installed one

from stiffspring import executors, store  # noqa: E402

HOLD_STORED = int(os.environ.get("STIFFSPRING_PROBE_HOLD_STORED", "0"))
HOLD_POINT = os.environ.get("STIFFSPRING_PROBE_HOLD_POINT", "")


def say(*words) -> None:
    os.write(sys.stdout.fileno(), (" ".join(map(str, words)) + "\n").encode())


def hold() -> None:
    say("holding", os.getpid())
    os.kill(os.getpid(), signal.SIGSTOP)


def first_to_hold(marker: str) -> bool:
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


_record, _run_point = store.ResultStore.record, executors.run_point
_counts = {"stored": 0, "points": 0}


def record(self, *args, **kwargs):
    _record(self, *args, **kwargs)
    _counts["stored"] += 1
    say("stored", _counts["stored"])
    if _counts["stored"] == HOLD_STORED:
        hold()


def run_point(*args, **kwargs):
    _counts["points"] += 1
    say("running", os.getpid(), _counts["points"])
    if HOLD_POINT:
        point, marker = HOLD_POINT.split(" ", 1)
        if _counts["points"] == int(point) and first_to_hold(marker):
            hold()
    return _run_point(*args, **kwargs)


store.ResultStore.record = record
executors.run_point = run_point

if __name__ == "__main__":
    from stiffspring.cli import main

    raise SystemExit(main())
