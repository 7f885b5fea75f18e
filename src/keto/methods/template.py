"""Template: copy the keypoints of the nearest successful trial (Chamfer matching with a yaw
search, :mod:`keto.policies.template`); its fit is the library of the successes among the trials."""

from __future__ import annotations

from pathlib import Path

from keto.errors import KetoError
from keto.methods.base import Budget, Method


class Template(Method):
    name = "template"
    label = "Template"
    colour = "tab:green"
    trains = True
    keypoints = True
    #: the library's file name inside a fit folder
    LIBRARY = "templates.npz"

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.policies.template import TemplatePolicy

        if checkpoint is None:
            raise KetoError("the template method needs a library: --checkpoint LIBRARY.npz or a dataset folder "
                            "(keto ships none)")
        return TemplatePolicy(task, checkpoint, explore=explore)

    def checkpoint_of(self, out: Path) -> Path:
        return Path(out) / self.LIBRARY

    def fit(self, task: str, folders: list[Path], out: Path, budget: Budget, progress: bool = True) -> Path:
        """The library of every success among the trials (the budget does not apply)."""
        from keto.policies.template import TemplateLibrary

        library = TemplateLibrary.from_datasets(folders)
        if library.meta.get("task") != task:
            raise KetoError(f"the template trials are {library.meta.get('task')} trials, not {task}")
        return library.save(self.checkpoint_of(out))

    def is_current(self, task: str, folders: list[Path], out: Path, budget: Budget) -> bool:
        """Whether the library was built from datasets of these names holding as many episodes
        as these do now (a folder may be a moved or linked copy of the one it was built from)."""
        from keto.data.store import open_dataset
        from keto.policies.template import TemplateLibrary

        path = self.checkpoint_of(out)
        if not path.is_file():
            return False
        try:
            meta = TemplateLibrary.load(path).meta
            now = [len(open_dataset(f)) for f in folders]
        except KetoError:
            return False
        sources, episodes = meta.get("sources", []), meta.get("episodes", [])
        if meta.get("task") != task or len(sources) != len(episodes):
            return False
        built = sorted(zip((Path(s).name for s in sources), episodes, strict=True))
        return built == sorted(zip((Path(f).name for f in folders), now, strict=True))
