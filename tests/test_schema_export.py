"""The committed JSON Schema files match the models; a change to a model without export is caught."""

from __future__ import annotations

import json

from gelstream.stream import messages
from gelstream.tools import export_schema


def test_committed_schema_is_current():
    assert export_schema.stale() == [], "run: python -m gelstream.tools.export_schema"


def test_every_header_model_has_a_schema_file():
    names = {p.name for p in export_schema.SCHEMA_DIR.glob("*.json")}
    assert names == {f"{k}.json" for k in messages.KINDS}
    for kind in messages.KINDS:
        schema = json.loads((export_schema.SCHEMA_DIR / f"{kind}.json").read_text())
        assert schema["properties"]["schema_version"]["const"] == messages.SCHEMA_VERSION
        assert schema["additionalProperties"] is False


def test_stale_detects_a_changed_missing_or_extra_file(tmp_path):
    assert export_schema.main(["--out", str(tmp_path)]) == 0
    assert export_schema.stale(tmp_path) == []
    (tmp_path / "frame.json").write_text("{}\n")
    (tmp_path / "ready.json").unlink()
    (tmp_path / "old.json").write_text("{}\n")
    assert export_schema.stale(tmp_path) == ["frame.json", "old.json", "ready.json"]
    assert export_schema.main(["--check", "--out", str(tmp_path)]) == 1
