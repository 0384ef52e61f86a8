"""Dataset roots: whether the paths a manifest names stay below its root (docs/method.md §2).

An absolute path, a ``..`` that climbs out or a symlink that leaves the root is refused by the readers
(:mod:`gaft.data.rgbd`, :mod:`gaft.data.hazard`), naming the line, unless they are given
``allow_outside_root=True`` (a shared image store).
"""

from __future__ import annotations

import os
from pathlib import Path

OUTSIDE_ROOT_HINT = ("keep the data below the root, or allow it for a shared image store (allow_outside_root=True: "
                     "--allow_outside_root true, --data.allow_outside_root true)")


class RootGuard:
    """Whether the paths a manifest names stay below its dataset root once symlinks are resolved.

    Folders are resolved once each (a manifest of thousands of frames names a few folders), a file
    only when it is itself a symlink.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.real = Path(os.path.realpath(self.root))
        self._folders: dict[str, Path] = {}

    def problem(self, relative: str) -> str | None:
        """Why ``relative`` (a manifest path) leaves the root, or None when it stays inside."""
        path = Path(relative)
        if path.is_absolute() or relative.startswith(("/", "\\")):
            return "it is an absolute path"
        key = path.parent.as_posix()
        folder = self._folders.get(key)
        if folder is None:
            folder = self._folders[key] = Path(os.path.realpath(self.root / path.parent))
        target = folder / path.name
        if os.path.islink(target):
            target = Path(os.path.realpath(target))
        if target.is_relative_to(self.real):
            return None
        how = "'..' climbs out of it" if ".." in path.parts else "a symlink leads out of it"
        return f"{how} (it resolves to {target})"
