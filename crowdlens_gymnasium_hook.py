"""Registers ``crowdlens/CrowdNav-v0`` with Gymnasium the moment Gymnasium is imported.

Gymnasium 1.x dropped gym 0.26's ``gymnasium.envs`` entry-point plugins, so a bare
``gymnasium.make("crowdlens/CrowdNav-v0")`` in a fresh interpreter would not know the id. The
``crowdlens-gymnasium.pth`` file that the install puts beside this module calls :func:`install`
at interpreter start; that only puts a finder at the head of ``sys.meta_path`` (no import of crowdlens,
torch or Gymnasium). When a program imports ``gymnasium``, the finder lets the normal import run,
then registers the id with a string entry point, so crowdlens itself is imported only by
``gymnasium.make``. Set ``CROWDLENS_NO_GYMNASIUM_HOOK=1`` to turn the hook off.

Kept to the standard library and apart from the ``crowdlens`` package on purpose: it runs in every
interpreter of the environment.
"""

from __future__ import annotations

import os
import sys

# Not typing.TYPE_CHECKING: typing, importlib.abc and importlib.util would cost 5-15 ms at every
# interpreter start; type checkers read any name TYPE_CHECKING as true.
TYPE_CHECKING = False
if TYPE_CHECKING:
    from collections.abc import Sequence
    from importlib.abc import Loader
    from importlib.machinery import ModuleSpec
    from types import ModuleType

ENV_ID = "crowdlens/CrowdNav-v0"
ENTRY_POINT = "crowdlens.gym:CrowdNavEnv"
DISABLE_VARIABLE = "CROWDLENS_NO_GYMNASIUM_HOOK"


class _RegisteringLoader:
    """Runs Gymnasium's own loader, then registers crowdlens's id in the fresh registry."""

    def __init__(self, loader: Loader) -> None:
        self._loader = loader

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        if ENV_ID not in module.registry:
            module.register(id=ENV_ID, entry_point=ENTRY_POINT)

    def __getattr__(self, name: str) -> object:
        # Resource readers, is_package and the like stay the original loader's.
        return getattr(self._loader, name)


class _GymnasiumImportFinder:
    """A ``sys.meta_path`` finder that finds nothing itself; wraps the real ``gymnasium`` loader once."""

    def find_spec(self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None) -> ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # one import only
        for finder in sys.meta_path:  # what the import system itself would ask next
            find = getattr(finder, "find_spec", None)
            spec: ModuleSpec | None = find(fullname, path, target) if find is not None else None
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _RegisteringLoader(spec.loader)  # type: ignore[assignment]  # a Loader by duck typing
                return spec
        return None


def install() -> None:
    """Add the finder unless disabled, Gymnasium is already imported, or it is in place."""
    if os.environ.get(DISABLE_VARIABLE) or "gymnasium" in sys.modules:
        return
    if not any(isinstance(finder, _GymnasiumImportFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, _GymnasiumImportFinder())  # ahead of the path finder that would find gymnasium
