"""Citations inside the repository resolve: `docs/method.md §N` to a section of the method document,
`eval/README.md, "Title"` to a section of eval/README.md, `docs/....md[, "Title"]` and
`eval/results/....md` to a file that exists (and a section of it), and every fine-tune option is in the
method document's option table with a decision record that exists. eval/README.md stays a reference
(at most 250 lines). Nothing cites a file outside the repository."""

from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
METHOD = REPO_ROOT / "docs" / "method.md"
EVAL_README = REPO_ROOT / "eval" / "README.md"
DECISIONS = REPO_ROOT / "docs" / "decisions"
# A cited markdown file inside the repository, and the section named after it, if any.
DOC_CITATION = re.compile(r'((?:docs|eval/results)/[\w./-]+?\.md)`?(?:,\s*"([^"]+)")?')


def _sources() -> dict[Path, str]:
    """Every text file of the repository (git's tracked and not-ignored files) but this test, with line
    breaks inside comments and docstrings joined, so a citation wrapped over two lines reads as one."""
    listed = subprocess.run(
        ["git", "-C", str(REPO_ROOT), "ls-files", "--cached", "--others", "--exclude-standard"],
        check=True, capture_output=True, text=True,
    ).stdout.split()  # fmt: skip
    out = {}
    for rel in listed:
        path = REPO_ROOT / rel
        if path.suffix not in (".py", ".md", ".json", ".toml", ".sh", "") or not path.is_file():
            continue
        if path.name == Path(__file__).name:
            continue
        text = path.read_text(errors="replace")
        out[path] = re.sub(r"[ \t]*\n[ \t]*(?:#[ \t]*)?", " ", text)
    assert len(out) > 50
    return out


def _headings(path: Path) -> set[str]:
    return {m.group(1).strip() for m in re.finditer(r"^#{2,3} (.+)$", path.read_text(), re.M)}


def test_method_sections_cited_in_the_code_exist():
    numbers = {m.group(1) for m in re.finditer(r"^## (\d+)\. ", METHOD.read_text(), re.M)}
    assert numbers == {"1", "2", "3", "4"}
    cited = []
    for path, text in _sources().items():
        for m in re.finditer(r"docs/method\.md §(\d+)(?:-(\d+))?", text):
            for n in filter(None, m.groups()):
                cited.append((path.relative_to(REPO_ROOT), n))
    assert len(cited) >= 10  # the code cites it (a regex that matched nothing would pass trivially)
    missing = [(str(p), n) for p, n in cited if n not in numbers]
    assert not missing, f"citations of sections docs/method.md does not have: {missing}"


def _option_table() -> str:
    return METHOD.read_text().split("### The fine-tune options", 1)[1].split("\n## ", 1)[0]


def test_eval_readme_sections_cited_anywhere_exist():
    titles = _headings(EVAL_README)
    cited = []
    for path, text in _sources().items():
        for m in re.finditer(r'eval/README(?:\.md)?`?,\s*"([^"]+)"', text):
            cited.append((str(path.relative_to(REPO_ROOT)), m.group(1).strip()))
    assert len(cited) >= 5
    missing = sorted({(p, t) for p, t in cited if t not in titles})
    assert not missing, f"eval/README.md has no section of these titles: {missing}"


def test_docs_cited_anywhere_exist_with_their_sections():
    cited = []
    for path, text in _sources().items():
        for m in DOC_CITATION.finditer(text):
            cited.append((str(path.relative_to(REPO_ROOT)), m.group(1), (m.group(2) or "").strip()))
    assert len(cited) >= 60  # code, READMEs and the docs cite the records and the benchmark page
    records = {f"docs/decisions/{r.name}" for r in DECISIONS.glob("[0-9][0-9][0-9][0-9]-*.md")}
    assert len(records) >= 10
    uncited = sorted(records - {doc for _, doc, _ in cited})
    assert not uncited, f"decision records nothing cites: {uncited}"
    assert any(doc == "docs/benchmarks.md" and title for _, doc, title in cited)
    missing = sorted({(p, doc) for p, doc, _ in cited if not (REPO_ROOT / doc).is_file()})
    assert not missing, f"these cite files that do not exist: {missing}"
    no_section = sorted(
        {(p, doc, title) for p, doc, title in cited if title and title not in _headings(REPO_ROOT / doc)}
    )
    assert not no_section, f"these cite sections that the file does not have: {no_section}"


def test_the_option_table_names_decision_records_that_exist():
    named = []
    for row in _option_table().splitlines():
        if row.startswith("| `"):
            cell = row.rsplit("|", 2)[-2].strip()
            records = re.findall(r"`(\d{4}-[a-z0-9-]+\.md)`", cell)
            assert records or cell.startswith("-"), f"a row of the option table names no record: {row}"
            named += records
    assert len(named) >= 20
    missing = sorted({r for r in named if not (DECISIONS / r).is_file()})
    assert not missing, f"the option table names records that docs/decisions/ does not have: {missing}"


def test_every_decision_record_has_its_four_parts_and_is_in_the_index():
    records = sorted(DECISIONS.glob("[0-9][0-9][0-9][0-9]-*.md"))
    assert len(records) >= 10
    index = (DECISIONS / "README.md").read_text()
    for record in records:
        assert {"Context", "Decision", "Evidence", "Consequences"} <= _headings(record), record.name
        assert f"`{record.name}`" in index, f"docs/decisions/README.md does not list {record.name}"


def test_eval_readme_is_a_reference_of_at_most_250_lines():
    lines = EVAL_README.read_text().splitlines()
    assert 100 <= len(lines) <= 250, len(lines)


def test_every_finetune_option_is_in_the_method_document():
    from lerobot_sodp.finetune.config import FinetuneConfig

    named = set(re.findall(r"`([a-z_]+)`", _option_table()))
    missing = [f.name for f in dataclasses.fields(FinetuneConfig) if f.name not in named]
    assert not missing, f"fine-tune options missing from docs/method.md's table: {missing}"


def test_nothing_cites_files_outside_the_repository():
    offenders = [
        str(path.relative_to(REPO_ROOT))
        for path, text in _sources().items()
        if re.search(r"\.\./shared|\bSODP\.md\b", text)
    ]
    assert not offenders, f"these cite files that are not in the repository: {offenders}"
