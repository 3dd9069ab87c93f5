"""One-sentence errors for the user: raise UserError at the boundary, `geosem` prints it and exits 2."""

from __future__ import annotations

import contextlib

import typer

from geosem_common.lifetime import sigterm_as_interrupt
from geosem_common.schema import SchemaError


class UserError(Exception):
    """A mistake the user can fix (bad path, unknown task, ...). The message is one sentence."""


@contextlib.contextmanager
def user_errors():
    """Turn UserError and the libraries' own input errors into `error: <sentence>` and exit 2.

    SIGTERM (`kill PID`) is handled like Ctrl-C: the command unwinds, removes what it had not
    finished writing, and exits 130.
    """
    try:
        with sigterm_as_interrupt():
            yield
    except (UserError, SchemaError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


@contextlib.contextmanager
def as_user_error():
    """Report a library's ValueError (an unknown task, a bad count, an unusable checkpoint: values
    the user gave) as a UserError; the libraries' messages are already one sentence."""
    try:
        yield
    except ValueError as e:
        raise UserError(str(e)) from None
