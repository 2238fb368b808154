"""Every command takes its options only as spelled in full (`common.cli.Parser`)."""

from __future__ import annotations

import pytest

from actors import main as actor_main
from deploy import cli
from learner import main as learner_main


@pytest.mark.parametrize(("parse", "argv", "abbreviated"), [
    (cli.build_parser().parse_args, ["up", "--actor", "3"], "--actor"),
    (cli.build_parser().parse_args, ["sweep", "--out", "x", "--seed", "2"], "--seed"),
    (learner_main.parse_args, ["--run-dir", "r", "--pres", "smoke"], "--pres"),
    (actor_main.parse_args, ["--preset", "smoke", "--epis", "1"], "--epis"),
])
def test_an_abbreviated_option_is_refused(parse, argv, abbreviated, capsys):
    """Parsed only: a regression would otherwise start what the line asks for."""
    with pytest.raises(SystemExit) as stopped:
        parse(argv)
    assert stopped.value.code == 2
    assert f"unrecognized arguments: {abbreviated}" in capsys.readouterr().err


def test_an_unknown_option_is_refused_by_its_subcommand_naming_the_nearest(capsys):
    """The refusal shows `quadnav up`'s usage, whose options the user needs, not the top
    command's, and the option meant."""
    with pytest.raises(SystemExit) as stopped:
        cli.build_parser().parse_args(["up", "--presett", "smoke"])
    assert stopped.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: quadnav up ") and "--eval-flights" in err
    assert err.rstrip().endswith(
        "quadnav up: error: unrecognized arguments: --presett smoke (did you mean --preset?)")
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["up", "--zzz"])
    assert capsys.readouterr().err.rstrip().endswith("unrecognized arguments: --zzz")


def test_the_options_in_full_still_parse():
    assert learner_main.parse_args(["--run-dir", "r", "--preset", "smoke"]).preset == "smoke"
