"""The documentation: every link resolves inside the repository (files and #anchors), the
README starts with the two commands (.ci/run runs the second), shows the frames figure and
puts the ROS usage before the offline command line; no file of the project numbers its
measurement history by work period instead of by date and commit."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".venv", ".git", "build", "install", "log", "__pycache__", ".pytest_cache"}
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FIRST_SCREEN = ["bash scripts/setup.sh && .venv/bin/iabc demo",
                ".venv/bin/python -m pytest -q"]


def _files(pattern: str) -> list[Path]:
    return sorted(p for p in ROOT.rglob(pattern)
                  if not SKIP_DIRS & set(p.relative_to(ROOT).parts[:-1])
                  and not any(part.endswith(".egg-info") for part in p.parts))


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces -> '-'."""
    text = re.sub(r"[`*_]|<[^>]+>", "", heading.strip()).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    out, in_code = set(), False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and line.startswith("#"):
            out.add(_slug(line.lstrip("#")))
    return out


def _links(md: Path) -> list[str]:
    text = md.read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # not in code blocks
    text = re.sub(r"`[^`\n]*`", "", text)               # nor in inline code
    return LINK.findall(text)


DOCS = _files("*.md")


def test_the_documents_are_found():
    names = {str(p.relative_to(ROOT)) for p in DOCS}
    assert {"README.md", "docs/DESIGN.md", "docs/PERFORMANCE.md",
            "docs/RELIABILITY.md"} <= names


@pytest.mark.parametrize("md", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_resolves_inside_the_repository(md):
    bad = []
    for target in _links(md):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (md.parent / path).resolve() if path else md
        try:
            dest.relative_to(ROOT)
        except ValueError:
            bad.append(f"{target}: outside the repository")
            continue
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{md.relative_to(ROOT)}: " + "; ".join(bad)


def test_readme_first_screen_frames_and_order():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert lines[0] == "```bash" and lines[3] == "```"
    assert [ln.split("#")[0].strip() for ln in lines[1:3]] == FIRST_SCREEN
    assert "](docs/frames.svg)" in text and (ROOT / "docs" / "frames.svg").is_file()
    svg = (ROOT / "docs" / "frames.svg").read_text(encoding="utf-8")
    for word in ("base", "tool", "lds", "workpiece", "laser plane", "emission point",
                 "commit"):  # the figure carries its date, commit and machine
        assert word in svg, word
    ros = text.index("## Using it in a ROS 2 cell")
    assert text.index("## Frames") < ros < text.index("## Offline: the `iabc` command line")
    assert text.index("ros2 launch", ros) < text.index(".venv/bin/iabc call", ros)
    for heading in ("## Error model off the sphere (no harm)", "## Offline replay at scale",
                    "### Connecting a real driver", "### The XYZ Euler angles are not URDF's rpy",
                    "## Failure modes"):
        assert heading in lines, heading


#: the word the project never uses for its own history (built, so this file does not hold it)
_PERIOD = "ses" + "sion"


def test_no_measurement_history_by_work_period():
    """Figures are dated by date and commit; no file of the repository (code, tests, docs,
    packaging) speaks of work periods."""
    import subprocess

    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode == 0:
        files = listed.stdout.split()
    else:  # not a git checkout (colcon's build copy): every file under the source tree
        skip = {".git", ".venv", "build", "install", "log", "__pycache__", ".pytest_cache"}
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                 if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]
    hits = []
    for name in files:
        p = ROOT / name
        if p.suffix in (".db3", ".mcap", ".npz", ".png", ".svg") or not p.is_file():
            continue
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        hits += [f"{name}:{i}" for i, line in enumerate(text.splitlines(), 1)
                 if _PERIOD in line.lower()]
    assert not hits, hits
