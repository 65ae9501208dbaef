"""The README's Python example (issue 7 §5) runs as written."""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    section = text[text.index("### From Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_python_example_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_example(), "README.md", "exec"), {"__name__": "readme"})
    (line,) = out.getvalue().splitlines()
    sample, estimate, arrow, corrected, iou = line.split()
    assert sample == "M_sphere" and estimate.startswith("sphere:r=19.22") and arrow == "->"
    assert corrected.startswith("sphere:r=") and corrected != estimate  # stage 3 moved it
    assert 0.0 <= float(iou) <= 1.0
    assert (tmp_path / "recordings/example.rrd").stat().st_size > 0
