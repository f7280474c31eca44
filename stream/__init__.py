"""The stream: wire codec, ZeroMQ sockets, the source, worker and aggregator stages, and the sinks.

The contract types moved to `gelstream.contract`; their old module names stay importable here.
"""

import sys as _sys

from gelstream.contract import frame, results, scene

for _name, _module in (("frame", frame), ("results", results), ("scene", scene)):
    _sys.modules.setdefault(f"{__name__}.{_name}", _module)
