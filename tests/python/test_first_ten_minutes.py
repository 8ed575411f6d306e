"""The named blocks of the README and the documentation pages, run as written from an empty folder
(no checkout there: the reference model ships in the package), each with what it must print or
write; `test_docs.py` runs every other Python block."""

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
#: Where the blocks live: the README and every page of the site.
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
#: The blocks the tests below run by name.
NAMED = ["python-overview", "first-ten-minutes", "highway-overview", "evaluate-your-own-agent", "evaluate-your-own-predictor"]


def _block(name: str = "first-ten-minutes") -> str:
    pages = [p.read_text() for p in PAGES if f"<!-- {name} -->" in p.read_text()]
    assert len(pages) == 1, f"the block {name} is on {len(pages)} pages, not one"
    text = pages[0]
    start = text.index(f"<!-- {name} -->")
    end = text.index(f"<!-- end {name} -->")
    body = text[start:end]
    return body[body.index("```python\n") + len("```python\n") : body.rindex("```")]


def test_the_python_overview_runs_as_written(tmp_path):
    run = subprocess.run([sys.executable, "-c", _block("python-overview")], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr


def test_the_first_ten_minutes_run_as_written(tmp_path):
    pytest.importorskip("matplotlib")
    run = subprocess.run([sys.executable, "-c", _block()], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    png = (tmp_path / "episode.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert (tmp_path / "frame.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "episode.gif").read_bytes()[:6] == b"GIF89a"
    assert "merged" in run.stdout


def test_the_highway_overview_runs_as_written(tmp_path):
    pytest.importorskip("highway_env")
    run = subprocess.run([sys.executable, "-c", _block("highway-overview")], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert "| conformal |" in run.stdout and (tmp_path / "out" / "episodes.csv").exists()
    assert (tmp_path / "data.json").stat().st_size > 1000


def test_the_evaluate_your_own_agent_block_runs_as_written(tmp_path):
    run = subprocess.run([sys.executable, "-c", _block("evaluate-your-own-agent")], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "| throttle |" in run.stdout and "| throttle-shielded | 0.1 |" in run.stdout
    assert run.stdout.count("McNemar") == 2


def test_the_evaluate_your_own_predictor_block_runs_as_written(tmp_path):
    run = subprocess.run([sys.executable, "-c", _block("evaluate-your-own-predictor")], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "'coverage':" in run.stdout
    assert "| conformal | 0.1 |" in run.stdout and "| conformal-cv | 0.1 | conformal |" in run.stdout
