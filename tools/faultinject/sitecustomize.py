"""Fault injector for tools/faults.py, loaded by a daemon started with this directory on
PYTHONPATH: holds the fsync of the Nth clip's temporary file (``MOCAP_FAULT_HOLD_CLIP_FSYNC=N``)
so that a SIGKILL lands while a clip is written but not yet renamed into place.

Nothing else changes: the daemon, its clip store and its file writes are the real ones; only
the moment of the kill is made certain instead of left to chance (a 1 s clip is written in a
few milliseconds)."""

import os
import sys
import time

_HOLD = int(os.environ.get("MOCAP_FAULT_HOLD_CLIP_FSYNC", "0") or 0)

if _HOLD > 0:
    _real_fsync = os.fsync
    _seen = [0]

    def _fsync(fd):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            target = ""
        name = os.path.basename(target)
        if name.startswith(".clip-") and name.endswith(".tmp"):
            _seen[0] += 1
            if _seen[0] == _HOLD:
                print(f"FAULT: holding the fsync of {target}", file=sys.stderr, flush=True)
                while True:  # until the kill
                    time.sleep(1.0)
        return _real_fsync(fd)

    os.fsync = _fsync
