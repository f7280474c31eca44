"""CI runs the README's set-up commands themselves: the parser finds them, and .ci/run runs nothing else.

(Running them from here would run the suite inside the suite; .ci/run does that on a fresh clone.)
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def parser():
    path = ROOT / ".ci" / "readme_setup.py"
    if not path.exists():
        pytest.skip("not a checkout: .ci/ is not installed with the package")
    spec = importlib.util.spec_from_file_location("readme_setup", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_gives_two_setup_commands_install_and_demo_then_tests(parser):
    first, second = parser.setup_commands((ROOT / "README.md").read_text(encoding="utf-8"))
    assert "pip install ." in first and "gelstream demo" in first
    assert "pip install -e '.[test]'" in second and second.rstrip().endswith("pytest")


def test_ci_installs_and_tests_only_through_the_readme_commands():
    script = (ROOT / ".ci" / "run").read_text()
    code = [ln for ln in script.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert any("readme_setup.py" in ln for ln in code)
    assert not [ln for ln in code if re.search(r"\bpip\b|\bpytest\b|gelstream ", ln)], "CI must not run its own copy"


def test_a_readme_without_numbered_setup_blocks_is_refused(parser):
    with pytest.raises(SystemExit, match="Set-up"):
        parser.setup_commands("# x\n\n## Usage\n")
    text = "## Set-up\n\n```bash\n# 1. only one\necho a\n```\n\n## Next\n"
    with pytest.raises(SystemExit, match="number its commands"):
        parser.setup_commands(text)
    two = text.replace("## Next", "```bash\n# 2. second\necho b && echo c\n```\n\n## Next")
    assert parser.setup_commands(two) == ["echo a", "echo b && echo c"]
