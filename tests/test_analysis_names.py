"""`gelstream.analysis`'s public names load on first use and keep their meaning whatever was imported first."""

import subprocess
import sys

import pytest

_CHECK = ("import gelstream.analysis as A, types; from gelstream.analysis import piv; "
          "assert callable(piv) and not isinstance(piv, types.ModuleType), piv; "
          "assert A.piv is piv and A.PivSettings.__name__ == 'PivSettings'; print('ok')")


@pytest.mark.parametrize("first", [
    "import gelstream.analysis.piv",  # the submodule first: the package attribute must stay the function
    "from gelstream.analysis.piv import piv as _",
    "import gelstream.analysis.events",  # a light submodule: nothing heavy yet
    "pass",
])
def test_piv_is_the_function_whatever_was_imported_first(first):
    out = subprocess.run([sys.executable, "-c", f"{first}; {_CHECK}"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_a_light_submodule_loads_no_numba():
    code = "import sys, gelstream.analysis.events; print('numba' in sys.modules, 'cv2' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "False"]
