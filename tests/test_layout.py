"""The project's layout: the top-level folders the brief names exist, and everything the
Dockerfile copies is in the repository (a missing COPY source fails the image build)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_top_level_folders_exist():
    for name in ("app", "sim", "static", "cases", "tests", "benchmarks"):
        assert (ROOT / name).is_dir(), name
    for name in ("pyproject.toml", "README.md", "Dockerfile", ".ci/run", "LICENSE"):
        assert (ROOT / name).is_file(), name
    assert any((ROOT / "static").iterdir())


def test_dockerfile_copies_only_what_exists():
    sources = []
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        words = line.split()
        if words and words[0] == "COPY":
            sources += [w for w in words[1:-1] if not w.startswith("--")]
    assert "static" in sources and "app" in sources
    for source in sources:
        assert (ROOT / source).exists(), f"Dockerfile copies {source}, which is not in the repo"
