"""The contract both sides of the wire share: frames, events, pair results and the scene models.

It imports neither `gelstream.acquisition` nor `gelstream.stream` (only `gelstream.analysis` for the
`Event` and `VectorField` data types and `gelstream.errors`), so imports point one way:
``acquisition -> contract``, ``stream -> acquisition, contract``, ``contract -> analysis``.

- `gelstream.contract.frame`: `Frame`, what every source yields;
- `gelstream.contract.results`: `PairResult` (and `Event`), what the aggregator hands its sinks;
- `gelstream.contract.scene`: `Scene` and its parts (`StreamConfig`, `PivConfig`, `MetricsConfig`, ...),
  the one home of every setting.

The old module names `gelstream.stream.frame`, `gelstream.stream.results` and `gelstream.stream.scene`
stay importable (aliases registered by `gelstream.stream`).
"""

from gelstream.analysis.events import Event

from .frame import Frame
from .results import PairResult

__all__ = ["Event", "Frame", "PairResult"]
