"""`--help` of our console scripts: the flags a user needs first, then the parser's full list.

The full list is draccus' (argparse's), cleaned of the section-marker comments (`# ---- Rollouts`) that
draccus joins onto the help text of the field below them.
"""

import io
import re
import sys
from collections.abc import Callable
from contextlib import redirect_stdout, suppress
from pathlib import Path

SECTION_MARKER = re.compile(r"^\s*# ---- (.+)$", re.MULTILINE)


def help_requested(argv: list[str]) -> bool:
    return any(arg in ("-h", "--help") for arg in argv[1:])


def section_titles(*sources: Path) -> list[str]:
    """The `# ---- Title` comments of config sources."""
    return [t.strip() for src in sources for t in SECTION_MARKER.findall(src.read_text())]


def strip_sections(text: str, titles: list[str]) -> str:
    """Remove `---- Title ` where draccus glued it in front of a field's help (it may wrap across lines)."""
    for title in titles:
        words = r"\s+".join(re.escape(w) for w in ["----", *title.split()])
        text = re.sub(words + r"\s+", "", text)
    return text


def print_help(header: str, render: Callable[[], object], titles: list[str] = ()) -> None:
    """Print `header`, then what `render()` prints for --help (cleaned), and exit 0."""
    buf = io.StringIO()
    with redirect_stdout(buf), suppress(SystemExit):
        render()
    sys.stdout.write(header.rstrip() + "\n\nAll flags:\n" + strip_sections(buf.getvalue(), list(titles)))
    sys.stdout.flush()
    sys.exit(0)
