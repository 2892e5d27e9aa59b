"""Loaded at interpreter start by processes whose PYTHONPATH names this folder (``tests.faults.fault_env``)."""

from __future__ import annotations

import os

if os.environ.get("RP2BUILD_FAULT_KILL"):
    import functools
    import glob
    import signal
    import threading
    import time

    import rp2build.runner as _runner

    _original = _runner._run_task

    def _arm(stage: str, segment: str) -> None:
        parts = os.environ["RP2BUILD_FAULT_KILL"].split(":")
        if len(parts) < 2 or parts[0] != stage or parts[1] != segment:
            return
        once = os.environ.get("RP2BUILD_FAULT_ONCE")
        if once:
            try:
                os.close(os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                return
        delay_s = float(parts[2]) if len(parts) > 2 and parts[2] else 0.1
        pattern = os.environ.get("RP2BUILD_FAULT_WHEN")

        def kill() -> None:
            if pattern:
                deadline = time.monotonic() + 600.0
                while not glob.glob(pattern) and time.monotonic() < deadline:
                    time.sleep(0.002)
            else:
                time.sleep(delay_s)
            os.kill(os.getpid(), signal.SIGKILL)

        threading.Thread(target=kill, daemon=True).start()

    @functools.wraps(_original)
    def _run_task(fn, stage, task):  # same name and module: pickled by reference, found again in the workers
        _arm(stage, task.segment)
        return _original(fn, stage, task)

    _runner._run_task = _run_task
