"""Mistakes a user makes on the command line end in one line that names the cause and the fix.

A `UsageError` is raised where we know the cause is what the user asked for (a path that is not there, an
unknown task, a bad option value). At our console scripts' entry points, `one_line_errors` turns it, and
the ValueError / OSError draccus wraps while it parses a config (a `__post_init__` check), into
`<prog>: error: <message>` on stderr and exit status 1, with no traceback. For LeRobot's own CLIs
(lerobot-train, lerobot-eval) on our configs, `install_excepthook` does the same for a `UsageError` only:
every other exception keeps its traceback. `--debug` on our scripts, or `LEROBOT_SODP_DEBUG=1`, keeps the
traceback of a user error too.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

DEBUG_ENV = "LEROBOT_SODP_DEBUG"


class UsageError(ValueError):
    """A mistake in what the user asked for; its message names the cause and the fix."""


class ExistingOutputError(UsageError, FileExistsError):
    """An output is there already and --overwrite is not set."""


def debug_requested() -> bool:
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def take_debug_flag(argv: list[str]) -> None:
    """Remove `--debug` / `--debug=true` from argv (draccus does not know it) and remember it."""
    for arg in list(argv[1:]):
        if arg == "--debug" or arg.startswith("--debug="):
            argv.remove(arg)
            if arg.split("=", 1)[-1].lower() not in ("false", "0", "no"):
                os.environ[DEBUG_ENV] = "1"


def _chain(exc: BaseException) -> Iterator[BaseException]:
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())


def usage_message(exc: BaseException, config_errors: bool) -> str | None:
    """The message to print for `exc`, or None when it is not a user error (its traceback is then shown).

    A UsageError anywhere in the chain is one. With `config_errors` (while a config is parsed and
    validated) so is the outermost ValueError / OSError under draccus' wrapper: draccus wraps a
    `__post_init__` check in "Couldn't instantiate class ...", which says nothing about the cause; a
    draccus error with no such cause is its own message (a value of the wrong type)."""
    chain = list(_chain(exc))
    for e in chain:
        if isinstance(e, UsageError):
            return _one_line(e)
    if not config_errors:
        return None
    from draccus.utils import DraccusException

    for e in chain:  # the outermost: a message of ours that wraps a lower-level cause is the one to show
        if isinstance(e, ValueError | OSError) and not isinstance(e, DraccusException):
            return _one_line(e)
    for e in reversed(chain):
        if isinstance(e, DraccusException):
            return _one_line(e)
    return None


@contextmanager
def one_line_errors(prog: str, config_errors: bool = False) -> Iterator[None]:
    """Exit with `<prog>: error: <message>` on a user error (see `usage_message`), unless debugging."""
    try:
        yield
    except Exception as exc:
        message = usage_message(exc, config_errors)
        if message is None or debug_requested():
            raise
        sys.exit(f"{prog}: error: {message}")  # printed to stderr, exit status 1


def install_excepthook() -> None:
    """Print an uncaught UsageError as one line; anything else goes to the previous hook unchanged."""
    previous = sys.excepthook
    if getattr(previous, "_sodp_usage_hook", False):
        return

    def hook(exc_type, exc, tb):
        message = usage_message(exc, config_errors=False) if exc is not None else None
        if message is None or debug_requested():
            previous(exc_type, exc, tb)
            return
        prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "error"
        print(f"{prog}: error: {message}", file=sys.stderr, flush=True)

    hook._sodp_usage_hook = True
    sys.excepthook = hook
