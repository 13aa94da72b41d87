"""A stand-in for pycolmap on a GPU machine where it is not installed (its wheel does not fit what travels there).

benchmarks/device_env.sh puts this folder on PYTHONPATH only when no real pycolmap imports. The package then
imports, and init=triangulated reads the points that benchmarks/device_init_cache.py computed on a machine with
pycolmap; any use of pycolmap itself (a cache miss) stops the run with the line below.
"""


class Missing(ImportError):
    """pycolmap was needed: the triangulation cache did not hold these views."""


def __getattr__(name: str):
    if name.startswith("_"):  # private and dunder probes (__version__, _repr_html_) find nothing, as on any module
        raise AttributeError(name)
    raise Missing("pycolmap is not installed on this machine: carry the triangulation cache of these views "
                  "(benchmarks/device_init_cache.py) and pass --set pipeline.model.triangulation.cache_dir=DIR")
