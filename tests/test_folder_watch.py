"""Folder watch: files picked up once complete, in natural order, once each; stop file and timeout."""

from __future__ import annotations

import io
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

from gelstream.acquisition import FolderWatchSource, open_source
from gelstream.errors import ConfigError, InputError
from gelstream.stream.scene import scene_from_dict


def _tiff_bytes(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, image, photometric="minisblack")
    return buf.getvalue()


def _image(i: int) -> np.ndarray:
    img = np.random.default_rng(i).integers(0, 5000, (24, 32), dtype=np.uint16)
    img[0, 0] = i  # frame id
    return img


class SlowWriter(threading.Thread):
    """Writes ``frame<i>.tif`` like a microscope: some slowly, one half-written for a while."""

    def __init__(self, folder: Path, order: list[int], *, partial: int, pause_s: float, stop: bool = True):
        super().__init__(daemon=True)
        self.folder, self.order, self.partial, self.pause_s, self.stop = folder, order, partial, pause_s, stop

    def run(self) -> None:
        for i in self.order:
            raw = _tiff_bytes(_image(i))
            path = self.folder / f"frame{i}.tif"
            with open(path, "wb") as fh:
                if i == self.partial:
                    fh.write(raw[: len(raw) // 3])
                    fh.flush()
                    time.sleep(4 * self.pause_s)  # longer than settle_s would need if size alone counted...
                    fh.write(raw[len(raw) // 3 : 2 * len(raw) // 3])
                    fh.flush()
                    time.sleep(4 * self.pause_s)
                    fh.write(raw[2 * len(raw) // 3 :])
                else:
                    fh.write(raw)
            time.sleep(self.pause_s)
        if self.stop:
            (self.folder / "STOP").write_text("")


def test_picks_up_complete_files_in_natural_order_once(tmp_path):
    order = [1, 2, 9, 10, 11]
    writer = SlowWriter(tmp_path, order, partial=10, pause_s=0.1)
    src = FolderWatchSource(tmp_path, interval_s=2.0, settle_s=0.25, poll_s=0.02, timeout_s=20.0)
    writer.start()
    t0 = time.monotonic()
    frames = list(src)
    writer.join(timeout=10)
    assert time.monotonic() - t0 < 15
    ids = [int(f.image[0, 0]) for f in frames]
    assert ids == order  # frame9 before frame10, each once
    for f, i in zip(frames, order, strict=True):
        np.testing.assert_array_equal(f.image, _image(i))  # the half-written file was taken only when whole
    assert [f.index for f in frames] == list(range(len(order)))
    assert [f.time_s for f in frames] == [0.0, 2.0, 4.0, 6.0, 8.0]
    assert src.shape == (24, 32) and src.dtype == np.uint16
    assert src.counts["bad_files"] == 0


def test_files_already_there_sort_naturally(tmp_path):
    for i in (10, 2, 1):
        (tmp_path / f"frame{i}.{'TIF' if i == 2 else 'tif'}").write_bytes(_tiff_bytes(_image(i)))
    (tmp_path / "frame3.txt").write_text("not a frame")
    (tmp_path / "STOP").write_text("")
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.05, poll_s=0.01, timeout_s=5.0)
    assert [int(f.image[0, 0]) for f in src] == [1, 2, 10]


def test_ends_after_timeout_without_stop_file(tmp_path):
    writer = SlowWriter(tmp_path, [1, 2], partial=-1, pause_s=0.05, stop=False)
    writer.start()
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.05, poll_s=0.02, timeout_s=0.6)
    t0 = time.monotonic()
    frames = list(src)
    elapsed = time.monotonic() - t0
    writer.join(timeout=5)
    assert [int(f.image[0, 0]) for f in frames] == [1, 2]
    assert 0.6 <= elapsed < 8.0


def test_bad_and_mismatched_files_are_skipped_and_counted(tmp_path):
    (tmp_path / "frame1.tif").write_bytes(_tiff_bytes(_image(1)))
    (tmp_path / "frame2.tif").write_bytes(b"II*\x00 this is not really a tiff")
    (tmp_path / "frame3.tif").write_bytes(_tiff_bytes(np.zeros((5, 5), np.uint16)))
    (tmp_path / "frame4.tif").write_bytes(_tiff_bytes(_image(4)))
    (tmp_path / "STOP").write_text("")
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.05, poll_s=0.01, timeout_s=5.0)
    assert [int(f.image[0, 0]) for f in src] == [1, 4]
    assert src.counts["bad_files"] == 2


def test_no_file_at_all_times_out_with_a_clear_error(tmp_path):
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.05, poll_s=0.01, timeout_s=0.3)
    with pytest.raises(InputError, match="no complete TIFF arrived"):
        _ = src.shape


def test_missing_folder_and_pacing_override(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        FolderWatchSource(tmp_path / "nope")
    scene = scene_from_dict({"source": {"kind": "folder_watch", "path": str(tmp_path)}, "interval_s": 1.0})
    assert isinstance(open_source(scene), FolderWatchSource)
    with pytest.raises(ConfigError, match="pacing"):
        open_source(scene, pacing="max")


def test_a_skipped_file_that_is_finished_later_is_taken(tmp_path):
    raw = _tiff_bytes(_image(7))
    path = tmp_path / "frame7.tif"
    path.write_bytes(raw[: len(raw) // 2])  # stalled writer: unchanged for longer than the give-up time
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.02, poll_s=0.01, timeout_s=5.0)
    deadline = time.monotonic() + 5.0
    while src.counts["bad_files"] == 0 and time.monotonic() < deadline:
        src._poll()
        time.sleep(0.01)
    assert src.counts["bad_files"] == 1
    path.write_bytes(raw)  # the writer finishes it
    (tmp_path / "STOP").write_text("")
    frames = list(src)
    assert [int(f.image[0, 0]) for f in frames] == [7]
    assert src.counts["bad_files"] == 0


def test_a_file_removed_after_it_was_taken_is_counted_not_fatal(tmp_path):
    for i in (1, 2):
        (tmp_path / f"frame{i}.tif").write_bytes(_tiff_bytes(_image(i)))
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.02, poll_s=0.01, timeout_s=5.0)
    deadline = time.monotonic() + 5.0
    while len(src._ready) < 2 and time.monotonic() < deadline:
        src._poll()
        time.sleep(0.01)
    assert src.shape == (24, 32)
    (tmp_path / "frame1.tif").unlink()  # moved away by the microscope software before we read it
    (tmp_path / "STOP").write_text("")
    assert [int(f.image[0, 0]) for f in src] == [2]
    assert src.counts["unreadable_files"] == 1


def _take_all(src: FolderWatchSource, limit_s: float = 60.0) -> list[np.ndarray]:
    got, t_end = [], time.monotonic() + limit_s
    for frame in src:
        got.append(np.array(frame.image))
        assert time.monotonic() < t_end, "the watch did not end"
    return got


def test_a_stack_the_microscope_appends_to_is_followed_page_by_page(tmp_path):
    """Before: a multi-page file appended page by page kept only its first page (1 of 8 frames)."""
    frames = [_image(i) for i in range(8)]
    stack = tmp_path / "stack.tif"

    def write() -> None:
        for k, img in enumerate(frames):
            tifffile.imwrite(stack, img, photometric="minisblack", append=k > 0)
            time.sleep(0.35)  # longer than settle_s: the watch sees a finished file between pages
        (tmp_path / "STOP").write_text("")

    writer = threading.Thread(target=write, daemon=True)
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.15, poll_s=0.03, timeout_s=20)
    writer.start()
    got = _take_all(src)
    writer.join(timeout=10)
    assert len(got) == 8
    np.testing.assert_array_equal(np.stack(got), np.stack(frames))


def test_a_preallocated_file_is_read_once_its_pixels_arrive(tmp_path):
    """Before: a file written at full size with zeros, pixels filled in later, was recorded as zeros."""
    img = _image(3)
    path = tmp_path / "prealloc.tif"
    tifffile.imwrite(path, np.zeros_like(img), photometric="minisblack")
    with tifffile.TiffFile(path) as tif:
        offset = tif.pages[0].dataoffsets[0]

    def fill() -> None:
        time.sleep(1.5)  # several settle periods of an unchanged, all-zero file
        with open(path, "r+b") as f:
            f.seek(offset)
            f.write(img.tobytes())
        time.sleep(0.5)
        (tmp_path / "STOP").write_text("")

    writer = threading.Thread(target=fill, daemon=True)
    src = FolderWatchSource(tmp_path, interval_s=1.0, settle_s=0.1, poll_s=0.03, timeout_s=20)
    writer.start()
    got = _take_all(src)
    writer.join(timeout=10)
    assert len(got) == 1
    np.testing.assert_array_equal(got[0], img)
