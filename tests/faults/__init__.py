"""Test-only fault injection: kill the process that runs one segment of one stage, mid-task.

Nothing of this lives in the package. A subprocess run gets it through :func:`fault_env`: its ``PYTHONPATH``
starts with ``tests/faults/site``, whose ``sitecustomize`` (imported by every Python process at start, so also by
the forkserver and the pool workers) wraps ``rp2build.runner._run_task`` when ``RP2BUILD_FAULT_KILL`` is set:

- ``RP2BUILD_FAULT_KILL=<stage>:<segment>[:<delay_s>]``: the process running that segment of that stage SIGKILLs
  itself ``delay_s`` (default 0.1) seconds into the task;
- ``RP2BUILD_FAULT_WHEN=<glob>``: instead, as soon as a path matching it exists (polled every 2 ms);
- ``RP2BUILD_FAULT_ONCE=<path>``: only the first process that manages to create that file does.
"""

from __future__ import annotations

import os
from pathlib import Path

FAULT_ENV = "RP2BUILD_FAULT_KILL"
FAULT_WHEN_ENV = "RP2BUILD_FAULT_WHEN"
FAULT_ONCE_ENV = "RP2BUILD_FAULT_ONCE"
SITE = Path(__file__).resolve().parent / "site"


def fault_env(kill: str, *, when: str | Path | None = None, once: str | Path | None = None) -> dict[str, str]:
    """Environment variables for a subprocess whose ``kill`` (``<stage>:<segment>[:<delay_s>]``) task dies."""
    env = {FAULT_ENV: kill, "PYTHONPATH": os.pathsep.join([str(SITE), *filter(None, [os.environ.get("PYTHONPATH")])])}
    if when is not None:
        env[FAULT_WHEN_ENV] = str(when)
    if once is not None:
        env[FAULT_ONCE_ENV] = str(once)
    return env
