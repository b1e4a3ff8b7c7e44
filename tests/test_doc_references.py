"""Citations inside the repository resolve: `docs/method.md §N` to a section of the method document,
`eval/README.md, "Title"` to a section of eval/README.md, and every fine-tune option is in the method
document's option table. Nothing cites a file outside the repository."""

from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
METHOD = REPO_ROOT / "docs" / "method.md"
EVAL_README = REPO_ROOT / "eval" / "README.md"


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


def test_eval_readme_sections_cited_anywhere_exist():
    titles = _headings(EVAL_README)
    cited = []
    for path, text in _sources().items():
        for m in re.finditer(r'eval/README(?:\.md)?`?,\s*"([^"]+)"', text):
            cited.append((str(path.relative_to(REPO_ROOT)), m.group(1).strip()))
    # the method document's option table names a section in each row
    table = METHOD.read_text().split("### The fine-tune options", 1)[1].split("\n## ", 1)[0]
    for row in table.splitlines():
        if row.startswith("| `"):
            cited += [("docs/method.md", t) for t in re.findall(r'"([^"]+)"', row.rsplit("|", 2)[-2])]
    assert len(cited) >= 20
    missing = sorted({(p, t) for p, t in cited if t not in titles})
    assert not missing, f"eval/README.md has no section of these titles: {missing}"


def test_every_finetune_option_is_in_the_method_document():
    from lerobot_sodp.finetune.config import FinetuneConfig

    table = METHOD.read_text().split("### The fine-tune options", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"`([a-z_]+)`", table))
    missing = [f.name for f in dataclasses.fields(FinetuneConfig) if f.name not in named]
    assert not missing, f"fine-tune options missing from docs/method.md's table: {missing}"


def test_nothing_cites_files_outside_the_repository():
    offenders = [
        str(path.relative_to(REPO_ROOT))
        for path, text in _sources().items()
        if re.search(r"\.\./shared|\bSODP\.md\b", text)
    ]
    assert not offenders, f"these cite files that are not in the repository: {offenders}"
