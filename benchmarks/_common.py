"""The names scripts not yet written against :mod:`harness` import: each is harness's (``run_cell`` is ``harness.session``)."""
from __future__ import annotations

from harness import (  # noqa: F401
    HIL_BASE,
    HIL_TASK,
    NOT_RESULT_SETTINGS,
    PIXEL_BASES,
    RESULTS,
    TASK_DEMOS,
    ZeroNoise,
    cell_threads,
    expert_chunk_set,
    finished_run,
    machine,
    pixel_base,
    quiet,
    task_base,
    write,
)
from harness import session as run_cell  # noqa: F401
