"""One-sentence errors for the user: raise UserError at the boundary, `geosem` prints it and exits 2."""

from __future__ import annotations

import contextlib
import errno
import os
import sys

import typer
from typer.core import TyperGroup

# The framework's exception classes by their public names only: typer >= 0.20 raises the
# exceptions of its own copy of click (a private module whose contents changed between releases),
# older typers click's. typer.BadParameter is public in all of them, and its bases are the
# UsageError and ClickException of whichever click raises.
def _base(name: str) -> type[Exception]:
    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == name)


ClickError = _base("ClickException")
UsageError = _base("UsageError")

from geosem_common.lifetime import interrupt_handled, sigterm_as_interrupt
from geosem_common.outputs import DiskFull, OutputBusy, full_disk_errno
from geosem_common.schema import SchemaError


class UserError(Exception):
    """A mistake the user can fix (bad path, unknown task, ...). The message is one sentence."""


@contextlib.contextmanager
def user_errors():
    """Turn UserError, the libraries' own input errors and a path too long for the file system
    into `error: <sentence>` and exit 2.

    SIGTERM (`kill PID`) is handled like Ctrl-C: the command unwinds, removes what it had not
    finished writing, and exits 130. A full disk and an output that another process writes are
    one sentence too (the writers remove what they had not finished first); so is a write that
    found no space where no writer said more (an OSError with ENOSPC or EDQUOT, named by its path).
    """
    try:
        with sigterm_as_interrupt():
            yield
    except (UserError, SchemaError, DiskFull, OutputBusy) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    except OSError as e:
        if e.errno == errno.ENAMETOOLONG:
            # a path the user gave (or one made from it) that the file system cannot even look up;
            # the output checks refuse such an output before any work, this is every other path
            typer.echo(f"error: {too_long(e.filename)}", err=True)
            raise typer.Exit(2) from None
        code = full_disk_errno(e)
        if code is None:
            raise
        full = DiskFull(e.filename or "an output", quota=code == errno.EDQUOT,
                        kept="free some space and run the command again")
        typer.echo(f"error: {full}", err=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        interrupt_handled()
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


def too_long(path) -> str:
    """The sentence for a path over the file system's limits (ENAMETOOLONG)."""
    if path is None:
        return "a path given is too long for the file system; choose a shorter one"
    text = os.fsdecode(path)
    shown = text if len(text) <= 60 else f"{text[:28]}...{text[-28:]}"
    longest = max((len(os.fsencode(p)) for p in text.split(os.sep)), default=0)
    try:
        path_max, name_max = os.pathconf("/", "PC_PATH_MAX"), os.pathconf("/", "PC_NAME_MAX")
        limits = f"; the limits here are {path_max} for a path, {name_max} for a name"
    except (OSError, ValueError):
        limits = ""
    return (f"the path {shown} is too long for the file system ({len(os.fsencode(text))} bytes, its longest name "
            f"{longest}{limits}); choose a shorter one")


@contextlib.contextmanager
def as_user_error():
    """Report a library's ValueError (an unknown task, a bad count, an unusable checkpoint: values
    the user gave) as a UserError; the libraries' messages are already one sentence."""
    try:
        yield
    except ValueError as e:
        raise UserError(str(e)) from None


class OneLineErrors(TyperGroup):
    """The root command: click's own usage errors (a missing option, a value that is not a
    number, an unknown command) are one `error:` line with exit 2, like every other user error,
    instead of a framed block."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except UsageError as e:
            if type(e).__name__ == "NoArgsIsHelpError":  # click >= 8.2: `geosem` alone prints the help
                e.show()
                sys.exit(e.exit_code)
            hint = f"; see `{e.ctx.command_path} --help`" if e.ctx is not None else ""
            # one line: click wraps long messages; pydantic prefixes its own
            message = " ".join(e.format_message().split()).replace("Value error, ", "").rstrip(".")
            typer.echo(f"error: {message}{hint}", err=True)
            sys.exit(2)
        except ClickError as e:
            typer.echo(f"error: {' '.join(e.format_message().split())}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("interrupted", err=True)
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)
