"""Makes `gymnasium.make("mac/SqueezeDrone-v0")` work after `import gymnasium` alone.

Gymnasium 1.x no longer loads the `gymnasium.envs` entry points that older releases read (the
project still declares one). Instead, the set-up writes a one-line `.pth` file into site-packages
that calls `install()` at interpreter start: it adds an import hook that registers the env right
after gymnasium itself is imported, so processes that never import gymnasium pay nothing.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import logging
import sys
from pathlib import Path

PTH_NAME = "mac_squeeze_gym.pth"
PTH_LINE = "import common.gym_plugin as _mac_gym; _mac_gym.install()\n"


def _register() -> None:
    try:
        from common.sim.registration import register_envs

        register_envs()
    except Exception:  # never break `import gymnasium` for the user
        logging.getLogger(__name__).exception("could not register mac/SqueezeDrone-v0")


class _GymnasiumFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        original = spec.loader.exec_module

        def exec_module(module):
            original(module)
            _register()

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    """Register now if gymnasium is loaded, else when it is first imported."""
    if "gymnasium" in sys.modules:
        _register()
    elif not any(isinstance(f, _GymnasiumFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _GymnasiumFinder())


def write_pth(site_packages: str | None = None) -> Path:
    """Write the `.pth` hook into site-packages (the set-up calls this once)."""
    import sysconfig

    target = Path(site_packages or sysconfig.get_paths()["purelib"]) / PTH_NAME
    target.write_text(PTH_LINE)
    return target


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    logging.getLogger(__name__).info("wrote %s", write_pth())
