"""The documentation: the site builds with ``mkdocs build --strict``, the README is a front page, every relative
link points at a file that exists, and no page reads as a work diary."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md"))
README = ROOT / "README.md"
CHANGELOG = ROOT / "CHANGELOG.md"

#: a Markdown link or image, ``[text](target)`` or ``![alt](target "title")``
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
#: fenced code blocks and inline code: their brackets are code, not links
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
INLINE_CODE = re.compile(r"`[^`\n]*`")

#: work-history phrases: a work period ("this stop", "the sixth stop"), an issue ("issue 13", "#13"), a commit
ORDINAL = "this|previous|last|next|first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth"
HISTORY = [
    re.compile(rf"\b(?:{ORDINAL})\s+stop\b", re.I),
    re.compile(r"\bissues?\s*#?\d+", re.I),
    re.compile(r"(?<![&\w])#\d{2,}\b"),
]
#: a commit hash: 7-40 lower-case hex characters with at least one digit and one letter
HEX = re.compile(r"\b[0-9a-f]{7,40}\b")


def _prose(text: str) -> str:
    """``text`` without its fenced code blocks and inline code spans."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def _hashes(text: str) -> list[str]:
    return [m for m in HEX.findall(text) if re.search(r"\d", m) and re.search(r"[a-f]", m)]


def test_site_builds_strict(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(tmp_path / "site")], capture_output=True, text=True, env=env, timeout=600,
                          cwd=tmp_path)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    assert (tmp_path / "site" / "index.html").is_file()
    assert (tmp_path / "site" / "api" / "index.html").is_file()


def test_readme_is_a_front_page():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 160
    assert "bash scripts/demo.sh" in text
    assert "bash scripts/test.sh" in text


@pytest.mark.parametrize("page", [README, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_exist(page):
    missing = []
    for target in LINK.findall(_prose(page.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue  # a URL (https:, mailto:) or an anchor on the same page
        path = target.split("#", 1)[0].split("?", 1)[0]
        if not (page.parent / path).exists():
            missing.append(target)
    assert not missing, f"{page.relative_to(ROOT)} links to files that do not exist: {missing}"


@pytest.mark.parametrize("page", [README, CHANGELOG, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_work_history(page):
    text = page.read_text(encoding="utf-8")
    found = [m.group(0) for rx in HISTORY for m in rx.finditer(text)] + _hashes(text)
    assert not found, f"{page.relative_to(ROOT)} reads as a work diary: {found}"


def test_history_patterns_catch_a_diary():
    # the patterns above, on the kind of text they must refuse, and on the kind they must let through
    diary = "In this stop, as the sixth stop found (issue #13, see #12), commit 5ef3b49 made it faster."
    assert sum(bool(rx.search(diary)) for rx in HISTORY) == 3 and _hashes(diary) == ["5ef3b49"]
    fine = "The search stops once the best cost is found; 1.25e+09 evaluations/s; kd[0]; a 2 x 2 plane; #ffffff"
    assert not any(rx.search(fine) for rx in HISTORY) and _hashes(fine) == []
