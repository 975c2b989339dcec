"""The docs site builds with `mkdocs build --strict` (a broken link, anchor, include or API
reference fails it), the README stays at most 200 lines, and every relative link in it exists."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO

README_MAX_LINES = 200


def _mkdocs_build(config_dir: Path, site: Path) -> subprocess.CompletedProcess:
    # not --quiet: it drops the warnings before --strict counts them, and the build passes
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")  # mkdocs-material's banner, not a build warning
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f",
                           str(config_dir / "mkdocs.yml"), "-d", str(site)],
                          cwd=config_dir, capture_output=True, text=True, timeout=300, env=env)


def _site_copy(tmp_path: Path) -> Path:
    """The site's sources in a folder of their own: docs/, mkdocs.yml, the two files the pages
    include (README.md, CHANGELOG.md) and the package the API page reads (a link)."""
    copy = tmp_path / "repo"
    shutil.copytree(REPO / "docs", copy / "docs")
    for name in ("mkdocs.yml", "README.md", "CHANGELOG.md"):
        shutil.copy2(REPO / name, copy / name)
    (copy / "hcexport").symlink_to(REPO / "hcexport", target_is_directory=True)
    return copy


def test_the_site_builds_strict(tmp_path):
    r = _mkdocs_build(REPO, tmp_path / "site")
    assert r.returncode == 0, r.stdout + r.stderr
    # the pages that include the README's tested C program and the changelog got them
    artifact = (tmp_path / "site" / "artifact" / "index.html").read_text(encoding="utf-8")
    assert "controller self-test failed" in artifact and "--8&lt;--" not in artifact
    changelog = (tmp_path / "site" / "changelog" / "index.html").read_text(encoding="utf-8")
    assert "bit-for-bit lineage" in changelog


def test_every_page_is_in_the_nav():
    nav = (REPO / "mkdocs.yml").read_text(encoding="utf-8")
    pages = sorted(p.name for p in (REPO / "docs").glob("*.md"))
    assert pages and [p for p in pages if f": {p}\n" not in nav] == []


def test_a_broken_link_fails_the_strict_build(tmp_path):
    """Planted fault: the same site plus one page with a link to a page that does not exist."""
    copy = _site_copy(tmp_path)
    r = _mkdocs_build(copy, tmp_path / "control")
    assert r.returncode == 0, r.stdout + r.stderr  # the copy builds as it is
    (copy / "docs" / "broken.md").write_text("# Broken\n\n[x](nope.md)\n", encoding="utf-8")
    config = copy / "mkdocs.yml"
    text = config.read_text(encoding="utf-8")
    assert text.count("\nnav:\n") == 1
    config.write_text(text.replace("\nnav:\n", "\nnav:\n  - Broken: broken.md\n"), encoding="utf-8")
    r = _mkdocs_build(copy, tmp_path / "broken")
    assert r.returncode != 0
    assert "nope.md" in r.stdout + r.stderr


def test_readme_is_at_most_200_lines():
    lines = (REPO / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; the reference belongs in docs/"


def test_every_relative_link_in_the_readme_exists():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    relative = [t.split("#")[0] for t in targets if not re.match(r"[a-z]+:", t) and not t.startswith("#")]
    assert relative, "expected links to the docs in README.md"
    missing = [t for t in relative if not (REPO / t).exists()]
    assert missing == [], missing
