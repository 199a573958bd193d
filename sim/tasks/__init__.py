"""Task registry: task name -> Task class."""

from __future__ import annotations

from sim.scene import SceneVariation
from sim.tasks.base import Task


def task_names() -> tuple[str, ...]:
    return ("cup", "fork")


def make_task(name: str, variation: SceneVariation | None = None) -> Task:
    if name == "cup":
        from sim.tasks.cup import CupTask

        return CupTask(variation)
    if name == "fork":
        from sim.tasks.fork import ForkTask

        return ForkTask(variation)
    raise ValueError(f"task: unknown task {name!r}; known: {list(task_names())}")
