"""The GPU machine only (on PYTHONPATH there, by perf/gpu_open3d/run.sh): Open3D's optional Python dependencies (web
visualizer, plotting), which the device lacks, replaced by inert modules, so `import open3d` works for the TSDF peer."""

import importlib.abc
import importlib.machinery
import sys
import types

NAMES = {"plotly", "dash", "flask", "werkzeug", "nbformat", "ipywidgets", "addict", "configargparse", "pyquaternion"}


class _Anything:
    def __init__(self, *a, **k):
        pass

    def __call__(self, *a, **k):
        return _Anything()

    def __getattr__(self, name):
        return _Anything()

    def __mro_entries__(self, bases):
        return (object,)


class _Module(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Anything()


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path, target=None):
        if fullname.split(".")[0] in NAMES:
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _Module(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        pass


sys.meta_path.append(_Finder())
