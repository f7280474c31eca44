"""Resume a run from what its ``run.h5`` holds, after its aggregator (or its source) died.

A run whose writer was killed (``kill -9``) leaves ``run.h5`` readable in SWMR
mode but still flagged "open for write", so HDF5 refuses to open it for
writing (the ``h5clear -s`` case). Resuming takes four steps, none of which
depends on the stream's transport:

1. `inspect_run` reads the file (SWMR read when the flag is set) and finds the
   shortest consistent prefix: the frame rows (``/frames/image``,
   ``image_index``, ``image_time_s``, ``uncaging_signal``,
   ``uncaging_signal_index``) present in every frame dataset with matching
   indices, the pair rows (``/frames/index`` grows last: a row there is in every
   per-pair dataset), up to the frame of the last complete pair (a frame row
   after it could be a pair whose result was not yet written), and the events
   emitted by then.
2. `check_resumable` refuses a scene that differs from the recorded one
   (naming every differing field) or a run that has nothing to resume.
3. `prepare_resume` makes the file writable again and cuts the partial rows: a
   flagged file is copied object by object by HDF5 itself (`h5py.Group.copy`,
   chunks as stored) into a clean file that replaces it; a cleanly closed one
   is opened for writing directly. ``/offline`` and the close-time attributes
   are removed (they are written again at the end) and ``resume_history``
   (JSON) says what was kept and dropped. ``run.rrd`` is set aside, never
   overwritten.
4. `rebuild` replays the kept frames and fields through a fresh
   `AnalysisCore` (the aggregator's own clock and `OnlineAnalysis`), in the
   recorded order, so the resumed aggregator continues with the state the dead
   one had; the replayed metrics are compared with the stored ones.

The source continues from `resume_point`: the last kept frame is the earlier
frame of the next pair (taken from ``/frames/image``, so the pair is the one
an uninterrupted run would analyse), the next seq, and the last pair's field
(the predictor an uninterrupted run would seed the next pair with).

The code is in two modules: `gelstream.stream.run_prefix` (steps 1-3: what a run.h5 holds, the checks, the
cut) and `gelstream.stream.rebuild` (step 4 and the source's resume point); this module names both.
"""

from __future__ import annotations

from .rebuild import (
    Rebuilt,
    ReplayedMessage,
    ResumePoint,
    load_resume_point,
    rebuild,
    replay,
    resume_aggregator,
    resume_point,
    save_resume_point,
)
from .run_prefix import (
    CLOSE_ATTRS,
    FRAME_SERIES,
    IGNORED_SCENE_FIELDS,
    LIBVER,
    PAIR_FIXED,
    PAIR_GROUPS,
    SCALE_ATTRS,
    TIME_ORIGIN,
    Recorded,
    ResumeError,
    check_resumable,
    check_same_recording,
    inspect_run,
    open_recorded,
    pair_datasets,
    prepare_resume,
    scene_differences,
    set_aside,
)

__all__ = [
    "CLOSE_ATTRS",
    "FRAME_SERIES",
    "IGNORED_SCENE_FIELDS",
    "LIBVER",
    "PAIR_FIXED",
    "PAIR_GROUPS",
    "SCALE_ATTRS",
    "TIME_ORIGIN",
    "Rebuilt",
    "Recorded",
    "ReplayedMessage",
    "ResumeError",
    "ResumePoint",
    "check_resumable",
    "check_same_recording",
    "inspect_run",
    "load_resume_point",
    "open_recorded",
    "pair_datasets",
    "prepare_resume",
    "rebuild",
    "replay",
    "resume_aggregator",
    "resume_point",
    "save_resume_point",
    "scene_differences",
    "set_aside",
]
