"""griffe extension for the API reference: load the repository's ``envs/`` as ``sb3_incrl.envs``.

pyproject.toml installs ``envs/`` as ``sb3_incrl.envs`` (``package-dir``), which griffe's
static finder does not follow; this attaches it where the installed package has it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import griffe

ENVS_INIT = Path(__file__).resolve().parent.parent / "envs" / "__init__.py"


class InstalledLayout(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        if pkg.name == "sb3_incrl" and "envs" not in pkg.members:
            pkg.set_member("envs", loader._load_module("envs", ENVS_INIT, parent=pkg))
