"""Package exports imported on first use (PEP 562), so that importing a light module stays light.

``afm.simulation`` exports the simulator beside its settings: reading a
settings file must not compile the loop, which an eager ``__init__`` would.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from importlib import import_module


def lazy_exports(
    package: str, exports: Mapping[str, str], namespace: Mapping[str, object]
) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of a package whose ``exports`` (name -> submodule) load on first use.

    Examples
    --------
    >>> getattr_, dir_ = lazy_exports("afm.simulation", {"load_probe": "probe"}, {})
    >>> getattr_("load_probe").__module__, dir_()
    ('afm.simulation.probe', ['load_probe'])
    """

    def __getattr__(name: str) -> object:
        if name not in exports:  # not an export: the import system then looks for a submodule of that name
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(f"{package}.{exports[name]}"), name)

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
