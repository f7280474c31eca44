"""gelstream: real-time streaming analysis of contracting active gels.

The subpackages are mapped from the repository's top-level folders:
``gelstream.acquisition`` (frame sources), ``gelstream.stream`` (wire contract,
sockets, processes, sinks), ``gelstream.analysis`` (pure numerics),
``gelstream.sim`` (lattice simulation and renderer).

This module stays import-light on purpose: importing a subpackage never pulls
in zmq, rerun or numba unless that subpackage needs them.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gelstream")
except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
    __version__ = "0+unknown"

__all__ = ["__version__"]
