"""docs/: the generated pages match the code, every key, finding and option is documented, and
every relative link of README.md and docs/*.md points to a file (and heading) that exists."""


from __future__ import annotations

import re
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import typer.main
from conftest import ROOT
from pydantic import BaseModel

from mmctl.cli import app
from mmctl.config import RawConfig
from mmctl.diagnostics import CODES

GEN = ROOT / "scripts" / "gen_docs.py"


GENERATED = ("docs/configuration.md", "docs/findings.md")


# Pages another part of issue 19 writes in parallel: links to them are checked once they exist.
PENDING = {"docs/status.md"}


def gen(root: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(root / "scripts" / "gen_docs.py"), *args],
                          capture_output=True, text=True, timeout=120)


def _models(tp, many: bool = False):
    """The pydantic models inside an annotation, and whether they are list items."""
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        yield tp, many
        return
    for arg in typing.get_args(tp):
        if isinstance(arg, type) or typing.get_origin(arg) is not None:
            yield from _models(arg, many or typing.get_origin(tp) is list)


def _fields(model: type[BaseModel], prefix: str = "") -> dict[str, typing.Any]:
    """Every dotted key of the schema (list items as [i]) -> its FieldInfo, found independently
    of the script."""
    out = {}
    for name, f in model.model_fields.items():
        out[prefix + name] = f
        for sub, many in _models(f.annotation):
            out |= _fields(sub, f"{prefix}{name}{'[i]' if many else ''}.")
    return out


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^## `mmctl (\w+)`$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.S | re.M)
    return {_slug(h) for h in re.findall(r"^#+ (.+)$", text, re.M)}


def _links(path: Path) -> list[str]:
    text = re.sub(r"^\s*```.*?^\s*```", "", path.read_text(encoding="utf-8"), flags=re.S | re.M)
    text = re.sub(r"`[^`\n]*`", "", text)  # code spans
    return re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", text)


def test_generated_pages_match_the_code():
    res = gen(ROOT, "--check")
    assert res.returncode == 0, res.stderr


def test_a_stale_page_fails_the_check_naming_the_command_and_is_regenerated(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(GEN, tmp_path / "scripts")
    (tmp_path / "docs").mkdir()
    for rel in GENERATED:
        shutil.copy(ROOT / rel, tmp_path / rel)
    page = tmp_path / "docs" / "configuration.md"
    committed = page.read_text(encoding="utf-8")
    stale = committed.replace("| `mpc.Np` |", "| `mpc.horizon` |", 1)
    assert stale != committed
    page.write_text(stale, encoding="utf-8")
    res = gen(tmp_path, "--check")
    assert res.returncode == 1
    assert "docs/configuration.md" in res.stderr and "python scripts/gen_docs.py" in res.stderr
    assert "findings.md" not in res.stderr
    assert page.read_text(encoding="utf-8") == stale  # --check writes nothing
    assert gen(tmp_path).returncode == 0
    assert page.read_text(encoding="utf-8") == committed
    assert gen(tmp_path, "--check").returncode == 0


def test_prose_outside_the_generated_blocks_is_kept(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(GEN, tmp_path / "scripts")
    (tmp_path / "docs").mkdir()
    for rel in GENERATED:
        shutil.copy(ROOT / rel, tmp_path / rel)
    page = tmp_path / "docs" / "findings.md"
    edited = page.read_text(encoding="utf-8").replace("# Findings", "# Findings (edited)", 1)
    page.write_text(edited, encoding="utf-8")
    assert gen(tmp_path, "--check").returncode == 0
    assert gen(tmp_path).returncode == 0 and page.read_text(encoding="utf-8") == edited


def test_every_config_key_is_documented_with_its_description():
    doc = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8").replace("\\|", "|")
    fields = _fields(RawConfig)
    assert {"mpc.Np", "plant.operating_points[i].h_s", "disturbance.noise.kind"} <= set(fields)
    assert len(fields) > 60
    for key, f in fields.items():
        assert f"| `{key}` |" in doc, key
        assert f.description, key
        assert " ".join(f.description.split()) in doc, key


def test_every_finding_code_is_documented_with_its_severity():
    doc = (ROOT / "docs" / "findings.md").read_text(encoding="utf-8")
    for code, text in CODES.items():
        assert f"| `{code}` | {text.split(':', 1)[0]} |" in doc, code


def test_every_command_and_option_is_documented_in_its_section():
    sections = _sections((ROOT / "docs" / "cli.md").read_text(encoding="utf-8"))
    commands = typer.main.get_command(app).commands
    assert set(commands) == set(sections)
    for name, cmd in commands.items():
        for param in cmd.params:
            for opt in param.opts:
                if opt.startswith("-") and opt != "--help":
                    assert re.search(rf"`{re.escape(opt)}\b", sections[name]), (name, opt)


def test_every_relative_link_points_to_an_existing_file_and_heading():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    checked = 0
    for page in pages:
        for target in _links(page):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            rel = dest.relative_to(ROOT).as_posix() if dest.is_relative_to(ROOT) else str(dest)
            if rel in PENDING and not dest.exists():
                continue
            assert dest.exists(), f"{page.name}: {target}"
            if anchor:
                assert anchor in _anchors(dest), f"{page.name}: {target}"
            checked += 1
    assert checked > 50


def test_the_readme_links_every_docs_page():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{page.name}" in readme, page.name
