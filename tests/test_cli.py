"""cli.dataclass_parser: one flag per field of a command's Args dataclass, its bases' fields included."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import pytest

from torchrl_riskworld.cli import dataclass_argv, dataclass_parser, option, parse_dataclass


@dataclass(kw_only=True)
class Base:
    data: Path = option(help="dataset")
    force: bool = option(False, "replace")


@dataclass(kw_only=True)
class Args(Base):
    out: Path = option(help="where")  # required after the base's defaulted fields: kw_only bases
    split: list[str] = option(["test"], "splits", nargs="+", choices=("val", "test"))
    mode: str = option("a", "mode (default: a)", choices=("a", "b"))
    rows: list[list[str]] = option([], "rows", nargs="+", action="append")
    panel: bool = option(False, "panel", action="store_true", exclusive="what")
    future: bool = option(False, "future", action="store_true", exclusive="what")
    frame: int | None = option(None, "frame")
    scale: float = option(1.5, "scale")


def _parse(argv):
    return parse_dataclass(Args, argv, prog="cmd")


def test_fields_types_defaults_and_inheritance():
    args = _parse(["--data", "D", "--out", "O"])
    assert args == Args(data=Path("D"), out=Path("O"))
    assert isinstance(args.data, Path) and args.split == ["test"] and args.rows == [] and args.frame is None
    args = _parse(
        [
            "--data",
            "D",
            "--out",
            "O",
            "--force",
            "--split",
            "val",
            "test",
            "--rows",
            "a",
            "b",
            "--rows",
            "c",
            "--panel",
            "--frame",
            "3",
            "--scale",
            "2",
        ]
    )
    assert args.force and args.split == ["val", "test"] and args.rows == [["a", "b"], ["c"]]
    assert args.panel and not args.future and args.frame == 3 and args.scale == 2.0
    assert _parse(["--data", "D", "--out", "O", "--force", "--no-force"]).force is False
    assert Args(data=Path("D"), out=Path("O")).split is not Args(data=Path("D"), out=Path("O")).split


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--out", "O"], "the following arguments are required: --data"),
        (["--data", "D", "--out", "O", "--split", "train"], "invalid choice: 'train'"),
        (
            ["--data", "D", "--out", "O", "--panel", "--future"],
            "argument --future: not allowed with argument --panel",
        ),
        (["--data", "D", "--out", "O", "--frame", "x"], "invalid int value: 'x'"),
    ],
)
def test_argparse_refuses(argv, message, capsys):
    with pytest.raises(SystemExit) as exited:
        _parse(argv)
    assert exited.value.code == 2 and message in capsys.readouterr().err


def test_help_shows_defaults_once_and_the_verbose_flag(capsys):
    with pytest.raises(SystemExit) as exited:
        _parse(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert exited.value.code == 0
    assert "--verbose" in text and "--force, --no-force replace (default: False)" in text
    assert "mode (default: a) " in text and "(default: 'a')" not in text  # the help speaks of its default
    assert "scale (default: 1.5)" in text and "frame (default: None)" not in text
    assert "dataset" in text and "--data DATA dataset (default" not in text  # required: no default shown


def test_formatter_and_epilog():
    parser = dataclass_parser(
        Base, prog="cmd", description="d", epilog="see docs", formatter_class=argparse.HelpFormatter
    )
    assert parser.epilog == "see docs" and parser.formatter_class is argparse.HelpFormatter


def test_an_unknown_type_is_refused():
    @dataclass
    class Bad:
        mapping: dict = option(None, "no flag for this")

    with pytest.raises(TypeError, match="Bad.mapping"):
        dataclass_parser(Bad, prog="cmd")


def test_dataclass_argv_round_trips():
    args = _parse(
        [
            "--data",
            "D",
            "--out",
            "O",
            "--split",
            "val",
            "--rows",
            "a",
            "b",
            "--rows",
            "c",
            "--future",
            "--frame",
            "0",
        ]
    )
    argv = dataclass_argv(args)
    assert argv == [
        "--data",
        "D",
        "--out",
        "O",
        "--split",
        "val",
        "--rows",
        "a",
        "b",
        "--rows",
        "c",
        "--future",
        "--frame",
        "0",
    ]
    assert _parse(argv) == args
    assert dataclass_argv(_parse(["--data", "D", "--out", "O"])) == ["--data", "D", "--out", "O"]


# Every command's --help: tests/test_cli_help.py.


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


@dataclass(kw_only=True)
class Action:
    out: Path | None = option(None, "create", exclusive="action", exclusive_required=True)
    check: Path | None = option(None, "check", exclusive="action", metavar="DIR")
    count: int = option(4, "count", type=_positive)


def test_a_required_group_and_a_parser_of_the_text(capsys):
    assert parse_dataclass(Action, ["--check", "D", "--count", "2"], prog="cmd") == Action(
        check=Path("D"), count=2
    )
    for argv, message in (
        ([], "one of the arguments --out --check is required"),
        (["--out", "O", "--count", "0"], "must be >= 1, got 0"),
    ):
        with pytest.raises(SystemExit):
            parse_dataclass(Action, argv, prog="cmd")
        assert message in capsys.readouterr().err
