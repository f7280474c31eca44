"""Imports point one way: analysis <- contract <- acquisition <- stream (no package imports back up)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _loaded_after(module: str) -> set[str]:
    code = (f"import sys, json; import {module}; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('gelstream.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return {".".join(m.split(".")[:2]) for m in json.loads(out.stdout)}


@pytest.mark.parametrize(("module", "forbidden"), [
    ("gelstream.analysis", {"gelstream.contract", "gelstream.acquisition", "gelstream.stream"}),
    ("gelstream.contract", {"gelstream.acquisition", "gelstream.stream"}),
    ("gelstream.contract.scene", {"gelstream.acquisition", "gelstream.stream"}),
    ("gelstream.acquisition", {"gelstream.stream"}),
])
def test_a_package_never_imports_the_ones_above_it(module, forbidden):
    assert _loaded_after(module) & forbidden == set()


def test_old_module_names_are_the_contract_modules():
    from gelstream.contract import frame, results, scene
    from gelstream.stream import frame as f2
    from gelstream.stream import results as r2
    from gelstream.stream import scene as s2

    assert (f2, r2, s2) == (frame, results, scene)
