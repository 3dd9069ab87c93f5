"""The root command's handler maps the framework's own exceptions to one line, whatever typer
release is installed (its classes are found through public names only)."""

from __future__ import annotations

import pytest
import typer

from geosem_cli.errors import ClickError, OneLineErrors, UsageError


def _app(exc: BaseException) -> typer.Typer:
    app = typer.Typer(cls=OneLineErrors, add_completion=False)

    @app.command()
    def boom() -> None:
        raise exc

    @app.command()
    def other() -> None:  # a second command, so `boom` is a subcommand as in `geosem`
        pass

    return app


def _run(exc: BaseException, capsys, *args: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        _app(exc)(["boom", *args])
    return e.value.code, capsys.readouterr().err


def test_the_bases_are_the_classes_typer_raises():
    assert issubclass(typer.BadParameter, UsageError) and issubclass(UsageError, ClickError)


def test_abort_is_an_interruption(capsys):
    code, err = _run(typer.Abort(), capsys)
    assert (code, err) == (130, "interrupted\n")


def test_a_usage_error_is_one_line_with_the_help_hint(capsys):
    code, err = _run(typer.BadParameter("the value is\nwrong"), capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and "the value is wrong" in err
    assert err.rstrip().endswith("boom --help`")


def test_an_unknown_option_is_one_line(capsys):
    code, err = _run(typer.Exit(0), capsys, "--nope")
    assert code == 2 and err.count("\n") == 1 and "--nope" in err


def test_another_framework_error_keeps_its_exit_code(capsys):
    error = ClickError("cannot open the file")
    error.exit_code = 3
    code, err = _run(error, capsys)
    assert (code, err) == (3, "error: cannot open the file\n")
