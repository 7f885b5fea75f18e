"""Tool-use tasks, one file each: hammer, push, reach, pull."""

from keto.tasks.base import LAYOUTS, Measurement, Task
from keto.tasks.hammer import Hammer
from keto.tasks.pull import Pull
from keto.tasks.push import Push
from keto.tasks.reach import Reach

TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (Hammer, Push, Reach, Pull)}


def make_task(name: str, layout: str = "fixed") -> Task:
    """A task by name (``hammer``, ``push``, ``reach``, ``pull``)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r} (expected one of {', '.join(TASKS)})")
    return TASKS[name](layout)


__all__ = ["LAYOUTS", "TASKS", "Measurement", "Hammer", "Pull", "Push", "Reach", "Task", "make_task"]
