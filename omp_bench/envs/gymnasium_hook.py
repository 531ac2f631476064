"""Every task registered with gymnasium as soon as both omp_bench and gymnasium are imported, in either order,
without `import omp_bench` importing gymnasium itself: that import costs about 0.15 s of CPU, which every command
(planning a 666-run sweep included) would pay. If gymnasium is already imported the tasks are registered at once;
otherwise a one-shot import hook registers them right after gymnasium's own import finishes."""
from __future__ import annotations

import importlib.abc
import importlib.util
import sys


def _register() -> None:
    mid_import = sys.modules.get("omp_bench.envs.gymnasium_env")
    if mid_import is not None and not hasattr(mid_import, "register_all"):
        return  # gymnasium imported by gymnasium_env's own first lines: that module registers the tasks at its end
    from omp_bench.envs.gymnasium_env import register_all

    register_all()


class _AfterGymnasiumImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)  # one shot; the other finders locate the real package
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module):
            exec_module(module)
            _register()

        spec.loader.exec_module = exec_then_register
        return spec


def install() -> None:
    if "gymnasium" in sys.modules:
        _register()
    elif not any(isinstance(f, _AfterGymnasiumImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasiumImport())
