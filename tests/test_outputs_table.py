"""The one outputs table: the README's outputs table is exactly the one generated from it."""

from __future__ import annotations

from pathlib import Path

from gelstream.stream.sinks.outputs_table import OUTPUTS, README_BEGIN, README_END, attributes, describe, markdown_table

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_outputs_table_is_the_generated_one():
    text = README.read_text()
    block = text[text.index(README_BEGIN) : text.index(README_END) + len(README_END)]
    assert block == markdown_table(), (
        "README outputs table differs from stream/sinks/outputs_table.py: "
        "run .venv/bin/python -m gelstream.stream.sinks.outputs_table README.md"
    )


def test_every_row_has_units_and_words_and_paths_are_unique():
    paths = [o.path for o in OUTPUTS]
    assert len(paths) == len(set(paths))
    for o in OUTPUTS:
        assert o.units and o.units.isascii() and len(o.description) > 10, o
    assert attributes("metrics/phase")["codes"] == '{"0": "lag", "1": "contraction", "2": "stationary"}'
    assert describe("/truth/n_pinned").units == "1" and describe("metrics/new_thing").units == "unknown"
