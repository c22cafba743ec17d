"""The project's own docs (docs/*.md) name everything the code defines for the file formats,
and nothing in the README, the docs or the configs points outside the repository."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from calib import calibration_file
from calib.registration import Registration
from sessions import schemas

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _code_spans(path: Path) -> set[str]:
    """Every `...` span of a Markdown file."""
    return set(re.findall(r"`([^`\n]+)`", path.read_text()))


def test_the_recording_format_names_every_topic_field_and_attachment():
    spans = _code_spans(DOCS / "recording-format.md")
    topics = {value for name, value in vars(schemas).items() if name.isupper() and isinstance(value, str)}
    topics = {t for t in topics if t.startswith("/")}
    assert topics >= schemas.IMAGE_TOPICS | set(schemas.JSON_SCHEMAS)  # the constants are all found
    missing = sorted(topics - spans)
    for schema in schemas.JSON_SCHEMAS.values():
        missing += [f"{schema['title']}.{field}" for field in schema["properties"] if field not in spans]
        missing += [schema["title"]] if schema["title"] not in spans else []
    for name in (
        schemas.SESSION_METADATA,
        schemas.END_STATE,
        schemas.PSF_REFERENCE,
        schemas.IMAGE_SCHEMA_NAME,
        "calibration.npz",
    ):
        missing += [name] if name not in spans else []
    missing += [e for e in schemas.ENCODING_DTYPES if e not in spans]
    assert not missing, f"docs/recording-format.md does not describe: {', '.join(missing)}"


def test_the_calibration_format_names_every_array_and_key():
    text = (DOCS / "calibration-format.md").read_text()
    spans = _code_spans(DOCS / "calibration-format.md")
    names = [*calibration_file.ARRAYS, "dark", "metadata", *calibration_file.GEOMETRY_KEYS]
    names += [f.name for f in dataclasses.fields(Registration)]
    missing = [name for name in names if name not in spans]
    assert not missing, f"docs/calibration-format.md does not describe: {', '.join(missing)}"
    assert f"`format_version` is {calibration_file.FORMAT_VERSION}" in text


def _shipped_text_files() -> list[Path]:
    files = [ROOT / "README.md", *DOCS.glob("*.md"), *(ROOT / "benchctl" / "configs").glob("*.yaml")]
    return [f for f in files if f.is_file()]


@pytest.mark.parametrize("path", _shipped_text_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_reference_outside_the_repository(path):
    """A clone is self-contained: no design or reference document the repository lacks."""
    text = path.read_text()
    outside = re.findall(r"\.\./shared|\bDESIGN\.md|\bSTYLE\.md|\breference/\w+\.md|\bchecks\.md", text)
    assert not outside, f"{path.relative_to(ROOT)} cites {sorted(set(outside))}, which a clone does not contain"


def test_the_readme_links_resolve():
    readme = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(((?!https?:|#)[^)\s]+)\)", readme)
    assert links, "the README links its docs"
    missing = [link for link in links if not (ROOT / link.split("#")[0]).exists()]
    assert not missing, f"README links to missing files: {missing}"
