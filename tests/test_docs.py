"""The docs site builds (mkdocs, strict: a broken link or an unresolvable API reference is an
error), its API page lists every public name, and the CLI page matches the parser."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import warp_organs as wo

ROOT = Path(__file__).resolve().parents[1]


def test_api_page_lists_every_public_name():
    text = (ROOT / "docs" / "reference" / "api.md").read_text()
    missing = [n for n in wo.__all__ if n != "__version__" and f"::: warp_organs.{n}\n" not in text]
    assert not missing, f"docs/reference/api.md misses {missing}"


def test_cli_page_is_up_to_date():
    r = subprocess.run([sys.executable, str(ROOT / "docs" / "gen_cli.py"), "--check"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_docs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (tmp_path / "site" / "reference" / "api" / "index.html").stat().st_size > 10_000
