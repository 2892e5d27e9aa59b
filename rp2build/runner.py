"""Where segments run. One task = one segment of one stage; failures are recorded, never swallowed.

``run_segments`` is the single entry point the stages call, so that process pools and Dask can be added behind
it without touching a stage.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from rp2build.errors import Rp2Error
from rp2build.io.atomic import write_json


@dataclass(frozen=True)
class SegmentTask:
    """One unit of work: a segment of a split."""

    split: str
    segment: str


@dataclass(frozen=True)
class TaskResult:
    task: SegmentTask
    ok: bool
    info: dict[str, Any]
    error: str | None = None


def failure_path(stage_dir: str | Path, task: SegmentTask) -> Path:
    return Path(stage_dir) / "_failed" / f"{task.split}__{task.segment}.json"


def run_segments(
    stage: str,
    stage_dir: str | Path,
    tasks: Sequence[SegmentTask],
    fn: Callable[[SegmentTask], dict[str, Any]],
) -> list[TaskResult]:
    """Run ``fn`` on every task, in order, recording failures under ``<stage_dir>/_failed/``.

    Args:
        stage: stage name, for the progress bar and messages.
        stage_dir: the stage's output folder.
        tasks: the segments to run.
        fn: does one segment (skipping it when its completion marker exists) and returns its info dict.

    Returns:
        One result per task, in the order of ``tasks``. A task that raised an ``Rp2Error`` has ``ok=False`` and
        its message in ``error`` (also written to its failure file); other exceptions are bugs and propagate.
    """
    results = []
    for task in tqdm(tasks, desc=stage, unit="segment", disable=None):
        fail_file = failure_path(stage_dir, task)
        try:
            info = fn(task)
        except Rp2Error as exc:
            write_json(
                fail_file,
                {"split": task.split, "segment": task.segment, "stage": stage, "error": str(exc),
                 "type": type(exc).__name__, "traceback": traceback.format_exc(limit=3)},
            )
            tqdm.write(f"rp2build {stage}: segment {task.segment} failed: {exc}")
            results.append(TaskResult(task, False, {}, str(exc)))
            continue
        fail_file.unlink(missing_ok=True)
        results.append(TaskResult(task, True, info))
    return results
