"""Pure numerics on arrays: PIV, strain, order, intermittency, events, stress model, statistics.

Nothing here does I/O or imports another gelstream subpackage (only the leaf
`gelstream.errors`).
"""

from .kernels import warm_up
from .piv import piv
from .piv_presets import PRESETS, PivSettings
from .vectorfield import VectorField

__all__ = ["PRESETS", "PivSettings", "VectorField", "piv", "warm_up"]
