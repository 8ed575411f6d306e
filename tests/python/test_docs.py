"""The documentation's code and facts: every Python block of the README and of `docs/` runs as
written from an empty folder (the named ones with their checks in `test_first_ten_minutes.py`),
and the policies page names every policy of the registry."""

import pathlib
import re
import subprocess
import sys

import pytest

import confmerge
from test_first_ten_minutes import NAMED, PAGES, ROOT

FENCE = re.compile(r"(?:^|\n)(?P<before>[^\n]*)\n```python\n(?P<code>.*?)\n```", re.S)


def _blocks():
    for page in PAGES:
        for i, match in enumerate(FENCE.finditer(page.read_text())):
            name = match["before"].strip().removeprefix("<!-- ").removesuffix(" -->")
            yield page.relative_to(ROOT), i, name, match["code"]


def test_every_named_block_has_its_test():
    names = [name for _, _, name, _ in _blocks() if name in NAMED]
    assert sorted(names) == sorted(NAMED), "a named block is missing, or its name is on two pages"


@pytest.mark.parametrize("page,index,name,code", [b for b in _blocks() if b[2] not in NAMED], ids=lambda v: str(v)[:40])
def test_every_other_python_block_runs_as_written(page, index, name, code, tmp_path):
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"{page}, Python block {index + 1}:\n{run.stderr}"


def test_the_policies_page_names_every_policy_of_the_registry():
    page = (ROOT / "docs" / "policies.md").read_text()
    missing = [p["name"] for p in confmerge.policies() if f"`{p['name']}`" not in page]
    assert not missing, f"docs/policies.md does not describe {missing}"
