"""gelstream: real-time streaming analysis of contracting active gels.

The subpackages are mapped from the repository's top-level folders:
``gelstream.acquisition`` (frame sources), ``gelstream.stream`` (wire contract,
sockets, processes, sinks), ``gelstream.analysis`` (pure numerics),
``gelstream.sim`` (lattice simulation and renderer).

This module stays import-light on purpose: importing a subpackage never pulls
in zmq, rerun or numba unless that subpackage needs them. It only points
numba's cache at a per-user folder (`gelstream._numba_cache`), so nothing is
ever written into the installed package.
"""

from importlib.metadata import PackageNotFoundError, version

from gelstream._numba_cache import configure_numba_cache

configure_numba_cache()  # before any subpackage imports numba: its cache never goes into this folder

try:
    __version__ = version("gelstream")
except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
    __version__ = "0+unknown"

#: Set by a pipeline for its stage processes: the folder of the gelstream the parent imported.
PARENT_PACKAGE_ENV = "GELSTREAM_PARENT_PACKAGE"

__all__ = ["PARENT_PACKAGE_ENV", "__version__"]
