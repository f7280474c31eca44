"""Print the README's set-up commands, one per line, in order (standard library only: runs before any install).

The README's "## Set-up" section holds fenced ``bash`` blocks whose first line
is a comment ``# 1. ...``, ``# 2. ...``; the command is the block's other
non-comment line(s), joined. Exits non-zero with a message when the section or
a numbered block is missing, so CI fails loudly instead of running nothing.
"""

from __future__ import annotations

import re
from pathlib import Path

BLOCK = re.compile(r"```bash\n(.*?)```", re.S)


def setup_commands(readme: str) -> list[str]:
    """The numbered set-up commands of a README text, in order."""
    section = re.search(r"^## Set-up\n(.*?)(?=^## )", readme, re.S | re.M)
    if section is None:
        raise SystemExit("README.md has no '## Set-up' section")
    numbered: dict[int, str] = {}
    for block in BLOCK.findall(section.group(1)):
        lines = [ln.strip() for ln in block.strip().splitlines() if ln.strip()]
        head = re.match(r"#\s*(\d+)\.", lines[0]) if lines else None
        if head is None:
            continue
        body = [ln for ln in lines[1:] if not ln.startswith("#")]
        if not body:
            raise SystemExit(f"README set-up block {head.group(1)} has no command")
        numbered[int(head.group(1))] = " ".join(body)
    if sorted(numbered) != list(range(1, len(numbered) + 1)) or len(numbered) < 2:
        raise SystemExit(f"README set-up must number its commands 1, 2, ...; found {sorted(numbered)}")
    return [numbered[k] for k in sorted(numbered)]


if __name__ == "__main__":
    root = Path(__file__).resolve().parents[1]
    for command in setup_commands((root / "README.md").read_text(encoding="utf-8")):
        print(command)
