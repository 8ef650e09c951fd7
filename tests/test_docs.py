"""The documents: the README stays a start page, the configuration reference is the generator's output,
links resolve, and no measurement history creeps back into the docs (it belongs in CHANGELOG.md)."""

import importlib.util
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = sorted((REPO / "docs").glob("*.md"))


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_config_reference_is_what_the_generator_writes_from_the_dataclasses():
    """Change a config dataclass (a key, a default, a docstring line) and this fails until
    `python tools/gen_config_docs.py` is rerun."""
    generated = _tool("gen_config_docs").render()
    assert (REPO / "docs" / "config-reference.md").read_text() == generated


def test_the_config_reference_has_a_row_for_every_key():
    import dataclasses

    from mtnerve.config import Config

    text = (REPO / "docs" / "config-reference.md").read_text()
    cfg = Config()
    for section in dataclasses.fields(Config):
        if not dataclasses.is_dataclass(getattr(cfg, section.name)):  # the top-level `algo`
            assert f"`{section.name}: " in text
            continue
        for f in dataclasses.fields(getattr(cfg, section.name)):
            assert f"| `{section.name}.{f.name}` |" in text


def test_the_readme_is_a_start_page_under_8_kb():
    assert len((REPO / "README.md").read_bytes()) < 8 * 1024


@pytest.mark.parametrize("path", [REPO / "README.md", *DOCS], ids=lambda p: p.name)
def test_no_development_history_in_the_readme_or_docs(path):
    text = path.read_text()
    # "stop N" and "ad hoc" were the lab notebook's words; runs/...-vN its per-version rows.
    for pattern in (r"\bstops? \d+", r"\bad hoc\b", r"runs/[\w-]*-v\d\b", r"\bv\d(?:'s)? code\b"):
        assert not re.search(pattern, text, re.IGNORECASE), f"{path.name}: {pattern}"


@pytest.mark.parametrize("path", [REPO / "README.md", REPO / "CHANGELOG.md", *DOCS], ids=lambda p: p.name)
def test_relative_links_point_at_files_that_exist(path):
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
        if "://" not in target:
            assert (path.parent / target).exists(), f"{path.name} links to {target}"
