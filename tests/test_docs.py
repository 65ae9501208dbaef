"""The README and docs/ (issue 19 §4–5): the README stays short, every relative link in it and
in docs/ resolves to a file of the repository, the README's set-up command 2 is the one `.ci/run`
runs, and the README's Python example runs as written (issue 7 §5)."""

import contextlib
import io
import re
from pathlib import Path
from urllib.parse import unquote

import pytest
from rerun.chunk import RrdReader

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
MAX_README_LINES = 300

_FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.S | re.M)  # fenced code blocks
_CODE_SPAN = re.compile(r"`[^`\n]*`")
_MD_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]*)>?(?:\s+[\"'][^)]*[\"'])?\s*\)")  # [text](target "title")
_IMG_SRC = re.compile(r"<img\b[^>]*?\bsrc\s*=\s*[\"']([^\"']+)[\"']", re.I)


def relative_links(text: str) -> list[str]:
    """The relative link targets of a markdown text (markdown links and images, ``<img src>``),
    anchors stripped; web links, mail links, pure anchors and anything in code are left out."""
    text = _CODE_SPAN.sub("", _FENCE.sub("", text))
    found = []
    for target in [*_MD_LINK.findall(text), *_IMG_SRC.findall(text)]:
        if re.match(r"[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("//"):  # http:, https:, mailto:
            continue
        path = unquote(target.split("#", 1)[0].split("?", 1)[0])
        if path:
            found.append(path)
    return found


def broken_links(page: Path, text: str | None = None) -> list[str]:
    """The relative links of ``page`` that name no file or folder inside the repository."""
    text = page.read_text() if text is None else text
    bad = []
    for link in relative_links(text):
        target = (page.parent / link).resolve()
        if not target.exists() or not target.is_relative_to(ROOT):
            bad.append(link)
    return bad


def test_the_readme_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines (at most {MAX_README_LINES}): move detail to docs/"


def test_docs_pages_exist():
    assert len(PAGES) > 1, "docs/ holds no page"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    assert not broken_links(page), f"{page.relative_to(ROOT)}: links to missing files: {broken_links(page)}"


def test_the_link_checker_sees_a_broken_link():
    """The checker finds a broken link and an image, and leaves web links, anchors and code alone."""
    text = ("[ok](docs/method.md#1-the-physical-setup) [gone](docs/no-such-page.md) ![img](docs/missing.png)\n"
            '<img src="docs/missing-too.png" width="200"> [web](https://example.org/x.md) [here](#commands)\n'
            "[titled](docs/fem.md \"The engine\") [out](../shared/design/method.md) `[code](nowhere.md)`\n"
            "```\n[fenced](nowhere-either.md)\n```\n")
    assert relative_links(text) == ["docs/method.md", "docs/no-such-page.md", "docs/missing.png", "docs/fem.md",
                                    "../shared/design/method.md", "docs/missing-too.png"]
    assert broken_links(README, text) == ["docs/no-such-page.md", "docs/missing.png", "../shared/design/method.md",
                                          "docs/missing-too.png"]


def test_ci_runs_the_readme_command_2_as_written():
    """`.ci/run` runs the README's command 2: the same line, character for character."""
    ci_command = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    block = re.search(r"```bash\n(.*?)```", README.read_text(), re.S).group(1).splitlines()
    command_2 = block[block.index(next(line for line in block if line.startswith("# 2."))) + 1]
    assert command_2 == ci_command


def _example() -> str:
    text = README.read_text()
    section = text[re.search(r"^#+ From Python", text, re.M).start():]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_python_example_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_example(), "README.md", "exec"), {"__name__": "readme"})
    (line,) = out.getvalue().splitlines()
    sample, model, estimate, arrow, corrected, iou = line.split()
    # the default model on the example is the physics model (a table and a calibration cover it)
    assert sample == "M_sphere" and model == "physics" and arrow == "->"
    assert estimate.startswith("sphere:r=") and corrected.startswith("sphere:r=")
    assert float(iou) > 0.9  # the truth is sphere:r=20: the corrected cavity overlaps it
    paths = set(RrdReader(str(tmp_path / "recordings/example.rrd")).store().schema().entity_paths())
    assert {"/world/M_sphere/G20/corrected", "/plots/M_sphere/G20/fem_misfit"} <= paths
