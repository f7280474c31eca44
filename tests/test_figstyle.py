"""The shared figure style: event labels never overlap, n on every box, units on axes, PNG + PDF/SVG."""

from __future__ import annotations

import numpy as np
import pytest

from gelstream.tools import figstyle as fs


def _boxes(fig, artists):
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    return [a.get_window_extent(renderer) for a in artists]


def test_event_labels_close_in_time_do_not_overlap():
    fig, ax = fs.figure()
    ax.plot([0, 100], [0, 1])
    events = [{"kind": k, "time_s": t} for k, t in
              (("stall_end", 10.0), ("detachment", 11.0), ("local_rupture", 12.5), ("hourglass", 60.0))]  # fmt: skip
    texts = fs.event_markers(ax, events)
    assert [t.get_text() for t in texts] == ["stall end", "detachment", "local rupture", "hourglass"]
    boxes = _boxes(fig, texts)
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert not boxes[i].overlaps(boxes[j]), (texts[i].get_text(), texts[j].get_text())


def test_every_box_has_its_n_and_an_empty_group_says_so(tmp_path):
    fig, ax = fs.figure()
    groups = [np.arange(5.0), np.array([np.nan, np.nan]), np.arange(12.0)]
    fs.boxplot_n(ax, groups, ["lag — a run with a very long name indeed", "contraction", "stationary"])
    texts = [t.get_text() for t in ax.texts]
    assert "n = 5" in texts and "n = 0" in texts and "n = 12" in texts and "no samples" in texts
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks[0].replace("\n", " ") == "lag — a run with a very long name indeed"  # wrapped, not cut
    written = fs.save(fig, tmp_path / "box.png", formats=("svg", "pdf"))
    assert [p.suffix for p in written] == [".png", ".svg", ".pdf"]
    assert all(p.stat().st_size > 1000 for p in written)


def test_labels_carry_units_from_the_outputs_table_and_bad_format_is_named(tmp_path):
    assert fs.axis_label("gel_area_um2") == "gel area (um^2)"
    assert fs.axis_label("metrics/hencky_areal_cum") == "areal Hencky strain, accumulated (1)"
    assert fs.legend_label("q_abs", "pinned") == "|Q| — pinned"
    assert fs.series_style(run=0, quantity=1)["linestyle"] != fs.series_style(run=0, quantity=0)["linestyle"]
    assert fs.run_color(0) != fs.run_color(1)
    fig, _ = fs.figure()
    with pytest.raises(ValueError, match=r"'tiff'.*png, pdf or svg"):
        fs.save(fig, tmp_path / "x.png", formats=("tiff",))
