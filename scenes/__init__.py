"""Scene registry: every subpackage of `scenes/` that exports `TASK` (a `bindgen.types.SceneTask`).

Adding a scene = adding a folder `scenes/NAME/` with an `__init__.py` defining `TASK` (whose
`name` is NAME) and its MJCF; nothing else changes.
"""

from __future__ import annotations

import functools
import importlib
import pkgutil

from bindgen.errors import ConfigError, UnknownChoiceError
from bindgen.types import SceneTask


@functools.lru_cache(maxsize=1)
def _registry() -> dict[str, SceneTask]:
    tasks: dict[str, SceneTask] = {}
    for info in pkgutil.iter_modules(__path__):
        if not info.ispkg:
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        task = getattr(module, "TASK", None)
        if task is None:
            continue
        if not isinstance(task, SceneTask):
            raise ConfigError(f"scenes.{info.name}.TASK must be a SceneTask, got {type(task).__name__}")
        if task.name != info.name:
            raise ConfigError(f"scenes.{info.name}.TASK.name is {task.name!r}; it must equal its folder name")
        tasks[task.name] = task
    return tasks


def available_scenes() -> list[str]:
    """Names of all registered scenes, sorted."""
    return sorted(_registry())


def get_scene(name: str) -> SceneTask:
    """The scene registered as `name`.

    Raises:
        UnknownChoiceError: `name` is not a registered scene (the message lists them).
    """
    tasks = _registry()
    if name not in tasks:
        raise UnknownChoiceError("scene", name, tasks)
    return tasks[name]
