"""The documentation stands alone: every file that the README, the docs, the code's docstrings and
comments, the experiments or the Makefile name exists in this repository (and every section they
name by heading exists in its page), the README stays a README, and nothing cites design notes that
live outside the repository. Plain text checks: no jax import, well under a second."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 220

# Folders never scanned: environments, run outputs, caches, build metadata.
SKIP_DIRS = {".git", ".venv", "runs", "__pycache__", ".pytest_cache"}
# Notes that were never part of the repository; built from parts so this file does not cite them.
OUTSIDE_NOTES = tuple(name + ".md" for name in ("DESIGN", "PAPER_SETTINGS", "BASELINES", "STYLE"))
# Bare names of files the tools write into an output folder (`ampo bench`, `ampo sweep`, `ampo plot`,
# experiments/env_speed.py, experiments/env_fidelity.py); a mention of one is not a reference to a repository file.
OUTPUT_FILES = {"bench.md", "ab.md", "summary.md", "env_speed.md", "env_fidelity.md", "mechanism.md"}

# docs/x.md, experiments/x.py, tests/x.py, src/x/y.py: relative to the repository root. Not when
# part of a longer path (runs/x/docs/..., /tmp/src/..., ../docs/...).
ROOT_PATH = re.compile(r"(?<![\w./~$-])((?:docs|experiments|tests|src)/[\w./-]*)")
BARE_MD = re.compile(r"(?<![\w./~$-])([\w-]+\.md)\b")
MD_LINK = re.compile(r"!?\[[^\]]*\]\(\s*([^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
# A section named after a page: docs/x.md, "Heading" or docs/x.md ("Heading").
SECTION = re.compile(r"(docs/[\w./-]+\.md)(?:,\s*|\s*\(\s*)\"([^\"]+)\"")
FENCE = re.compile(r"^\s*(```|~~~)")


def _skipped(rel: Path) -> bool:
    parts = rel.parts
    if any(p in SKIP_DIRS or p.endswith(".egg-info") for p in parts):
        return True
    return len(parts) >= 2 and parts[:2] == ("tests", "golden") and rel.suffix == ".csv"


def _repo_files() -> list[Path]:
    """The repository's files: tracked and new (untracked, not ignored) ones if git is there, else a
    walk of the tree; relative paths, minus the skipped folders and the golden metrics."""
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                             cwd=ROOT, capture_output=True, check=True, timeout=30).stdout.decode()
        rels = [Path(p) for p in out.split("\0") if p]
    except (OSError, subprocess.SubprocessError):
        rels = [p.relative_to(ROOT) for p in ROOT.rglob("*") if p.is_file()]
    return sorted(r for r in rels if not _skipped(r) and (ROOT / r).is_file())


FILES = _repo_files()
BASENAMES = {r.name for r in FILES}


def _text(rel: Path):
    try:
        return (ROOT / rel).read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError):
        return None  # binary (figures) or unreadable


def _group(name: str) -> list[Path]:
    """The files each test scans."""
    if name == "docs":
        return [r for r in FILES if r == Path("README.md") or (r.parts[0] == "docs" and r.suffix == ".md")]
    code = [r for r in FILES if (r.parts[0] in ("src", "tests") and r.suffix == ".py")
            or r.parts[0] == "experiments" or r in (Path("Makefile"), Path(".ci/run"), Path("pyproject.toml"))]
    return [r for r in code if r != Path(__file__).resolve().relative_to(ROOT)]


def _lines(rel: Path):
    text = _text(rel)
    return [] if text is None else text.splitlines()


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, markup and punctuation dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())  # a link keeps its text
    text = text.replace("`", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def headings(rel: Path) -> list[str]:
    """The headings of a markdown file, outside code fences."""
    found, fenced = [], False
    for line in _lines(rel):
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6} ", line):
            found.append(line.lstrip("#").strip())
    return found


def anchors(rel: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for h in headings(rel):
        s = slug(h)
        n = seen.get(s, 0)
        out.add(s if n == 0 else f"{s}-{n}")
        seen[s] = n + 1
    return out


def _exists(rel: Path) -> bool:
    return (ROOT / rel).exists()


def _check_root_path(ref: str, after: str) -> str | None:
    """Why a root-relative reference is broken, or None. Patterns (experiments/*.toml, OUT/<cell>)
    and folders that exist pass."""
    if after[:1] in ("*", "<", "{", "$", "["):
        return None
    ref = ref.rstrip(".,:;")
    return None if _exists(Path(ref)) else "no such file"


def _broken_references(rel: Path, *, markdown: bool) -> list[str]:
    problems = []
    for n, line in enumerate(_lines(rel), 1):
        where = f"{rel}:{n}"
        for m in ROOT_PATH.finditer(line):
            why = _check_root_path(m.group(1), line[m.end():m.end() + 1])
            if why:
                problems.append(f"{where}: {m.group(1).rstrip('.,:;')} ({why})")
        for m in BARE_MD.finditer(line):
            name = m.group(1)
            if not markdown and line[m.start() - 1:m.start()] in ("'", '"'):
                continue  # a string literal in code: a file the code makes (tmp_path / "new.md")
            if name not in BASENAMES and name not in OUTPUT_FILES:
                problems.append(f"{where}: {name} (no file of that name in the repository)")
        for m in SECTION.finditer(line):
            page, section = Path(m.group(1)), m.group(2)
            if _exists(page) and not any(h.lower().startswith(section.lower()) for h in headings(page)):
                problems.append(f'{where}: {page}, "{section}" (no such heading in {page})')
        if markdown:
            for m in MD_LINK.finditer(line):
                problems += _broken_link(rel, where, m.group(1))
    return problems


def _broken_link(rel: Path, where: str, target: str) -> list[str]:
    """A markdown link: relative to the file that holds it; an anchor must be one of the page's."""
    if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
        return []
    path, _, fragment = target.partition("#")
    dest = rel if not path else Path(*(rel.parent / path).parts)
    resolved = (ROOT / dest).resolve()
    if not resolved.exists():
        return [f"{where}: link {target} (no such file: {dest})"]
    if ROOT not in resolved.parents and resolved != ROOT:
        return [f"{where}: link {target} (outside the repository)"]
    if fragment and resolved.suffix == ".md" and fragment not in anchors(resolved.relative_to(ROOT)):
        return [f"{where}: link {target} (no heading with anchor #{fragment} in {resolved.relative_to(ROOT)})"]
    return []


def _report(problems: list[str]) -> str:
    return f"{len(problems)} broken reference(s):\n  " + "\n  ".join(problems)


def test_readme_is_at_most_220_lines():
    n = len(_lines(Path("README.md")))
    assert n <= README_MAX_LINES, f"README.md has {n} lines; keep it under {README_MAX_LINES} and move detail to docs/"


def test_readme_and_docs_name_only_files_and_sections_that_exist():
    problems = [p for rel in _group("docs") for p in _broken_references(rel, markdown=True)]
    assert not problems, _report(problems)


def test_code_experiments_and_makefile_name_only_files_and_sections_that_exist():
    problems = [p for rel in _group("code") for p in _broken_references(rel, markdown=False)]
    assert not problems, _report(problems)


@pytest.mark.parametrize("group", ["docs", "all"])
def test_no_file_cites_notes_kept_outside_the_repository(group):
    files = _group("docs") if group == "docs" else FILES
    problems = []
    for rel in files:
        if rel == Path(__file__).resolve().relative_to(ROOT):
            continue
        for n, line in enumerate(_lines(rel), 1):
            problems += [f"{rel}:{n}: {name}" for name in OUTSIDE_NOTES if name in line]
            if "../shared" in line:
                problems.append(f"{rel}:{n}: ../shared")
    assert not problems, ("these cite notes that are not in the repository (cite docs/design.md or "
                          "docs/paper_settings.md instead):\n  " + "\n  ".join(problems))


def test_every_doc_page_is_linked_from_the_readme():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    linked = {Path(t.partition("#")[0]) for t in MD_LINK.findall(readme)}
    pages = {r for r in FILES if r.parts[0] == "docs" and r.suffix == ".md"}
    missing = sorted(str(p) for p in pages - linked)
    assert not missing, f"docs pages the README does not link: {', '.join(missing)}"


def test_slug_follows_github_anchors():
    assert slug("`ampo sweep` and sweep files") == "ampo-sweep-and-sweep-files"
    assert slug("hopper: AMPO against MBPO, the first 3 epochs") == "hopper-ampo-against-mbpo-the-first-3-epochs"
    assert slug("inverted_pendulum, paper preset, 3 seeds") == "inverted_pendulum-paper-preset-3-seeds"
    assert slug("`--out` or `--resume` is refused") == "--out-or---resume-is-refused"
