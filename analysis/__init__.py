"""Pure numerics on arrays: PIV, strain, order, intermittency, events, stress model, statistics.

Nothing here does I/O or imports another gelstream subpackage (only the leaf
`gelstream.errors`).

The names below load on first use (PEP 562): importing a light submodule such as
``gelstream.analysis.events`` does not pull in the PIV engine's numba, scipy.fft and
OpenCV (1-1.5 s of a stage's start-up on 2 cores).
"""

from __future__ import annotations

import sys
from importlib import import_module
from types import ModuleType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .kernels import warm_up
    from .piv import piv
    from .piv_presets import PRESETS, PivSettings
    from .vectorfield import VectorField

__all__ = ["PRESETS", "PivSettings", "VectorField", "piv", "warm_up"]

_WHERE = {"piv": ".piv", "PRESETS": ".piv_presets", "PivSettings": ".piv_presets", "VectorField": ".vectorfield",
          "warm_up": ".kernels"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(import_module(_WHERE[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])


class _Package(ModuleType):
    """The package's module type: the function `piv` keeps its name once the submodule ``piv`` is imported.

    Importing ``gelstream.analysis.piv`` (the module) sets the package's attribute ``piv`` to that
    module; eager imports used to rebind it to the function right after, a lazy name must do it here.
    """

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "piv" and isinstance(value, ModuleType):
            value = value.piv
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
