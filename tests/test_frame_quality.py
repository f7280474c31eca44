"""Bad frames (flash, defocus, empty) from image statistics and PIV validity, against the synthetic camera's truth."""

import numpy as np
import pytest

from gelstream.acquisition.synthetic import SyntheticCamera
from gelstream.analysis.frame_quality import FrameQuality, frame_stats
from gelstream.errors import ConfigError
from gelstream.stream.scene import SyntheticSourceConfig


def _camera(**kw):
    base = dict(kind="synthetic", motion="free", n_frames=30, height_px=96, width_px=128, seed=2,
                strain_rate_per_frame=0.02, uncaging_frame=3, gel_width_px=100, gel_height_px=60, noise_rel=0.03)
    return SyntheticCamera(SyntheticSourceConfig(**{**base, **kw}), interval_s=20.0)


@pytest.mark.parametrize("texture", ["blobs", "particles", "filaments", "photo"])
def test_flash_and_defocus_frames_are_found_and_nothing_else(texture):
    # a fast free contraction (2 %/frame), 5 %/min bleaching and 0.5 px/frame drift are not artefacts
    cam = _camera(texture=texture, flash_frames=[3, 17], defocus_frames=[9, 10], bleach_per_min=5.0,
                  drift_px_per_frame=(0.5, -0.3))
    fq = FrameQuality()
    bad = [i for i in range(cam.n_frames) if fq.add_frame(cam.image(i)[0], index=i).bad]
    truth = [i for i in range(cam.n_frames) if cam.truth(i)["flash"] or cam.truth(i)["defocus"]]
    assert bad == truth == [3, 9, 10, 17]
    assert fq.verdicts[3].reasons == ("flash",) and "defocus" in fq.verdicts[9].reasons
    assert fq.counts["bad_frames"] == 4 and fq.counts["bad_flash"] == 2 and fq.counts["bad_defocus"] == 2


def test_a_flash_spoils_both_its_pairs_and_pairs_are_counted():
    cam = _camera(flash_frames=[6])
    fq = FrameQuality()
    pairs = []
    for i in range(12):
        fq.add_frame(cam.image(i)[0], index=i)
        if i:
            pairs.append(fq.pair_bad(i, valid_fraction=0.9)[0])
    assert [i + 1 for i, b in enumerate(pairs) if b] == [6, 7]
    assert fq.counts["bad_pairs"] == 2
    # a pair whose PIV valid fraction collapses is bad although both frames look fine
    assert fq.pair_bad(12, valid_fraction=0.2) == (True, ("piv_invalid",))


def test_a_flash_at_the_first_frame_spoils_the_first_pair():
    cam = _camera(flash_frames=[0], uncaging_frame=0)
    fq = FrameQuality()
    for i in range(4):
        fq.add_frame(cam.image(i)[0], index=i)
    assert fq.pair_bad(1)[0] and not fq.pair_bad(2)[0] and not fq.pair_bad(3)[0]


def test_an_empty_frame_is_bad_and_a_lasting_change_becomes_the_new_normal():
    cam = _camera(motion="still")
    fq = FrameQuality()
    for i in range(5):
        assert not fq.add_frame(cam.image(i)[0], index=i, gel_area_px=5000.0).bad
    assert fq.add_frame(cam.image(5)[0], index=5, gel_area_px=0.0).reasons == ("empty",)
    # the exposure doubles for good: three frames flagged alike, then the reference follows
    flags = [fq.add_frame(cam.image(i)[0].astype(np.float32) * 2.0 + 3000, index=i).bad for i in range(6, 12)]
    assert flags == [True, True, False, False, False, False] and fq.counts["reference_resets"] == 1


def test_stats_and_bad_parameters():
    flat = np.full((32, 32), 100, np.uint16)
    s = frame_stats(flat)
    assert s.mean == pytest.approx(100.0) and s.contrast == 0.0 and s.sharpness == 0.0
    with pytest.raises(ConfigError, match="image"):
        frame_stats(np.zeros(5))
    with pytest.raises(ConfigError, match="valid_drop"):
        FrameQuality(valid_drop=1.5)
    with pytest.raises(ConfigError, match="history"):
        FrameQuality(history=2)
