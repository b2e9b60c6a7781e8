"""Every numeric option of every subcommand, walked from ``build_parser()`` (a new option is covered
without being listed): ``nan``, ``inf``, ``-1`` and ``0`` are refused while the command line is parsed
(exit 2 naming the option, no traceback, before any work), except the few values listed in ``ALLOWED``,
each with what it means."""

import argparse
import math

import pytest

from pipeline.cli import build_parser, main
from pipeline.cli.options import Number, OptionValueError, number_list, parse_values, real, whole

VALUES = ("nan", "inf", "-1", "0")

# (commands, option, value): reason it is a meaningful value, not a mistake
_ALLOWED = [
    (("normalize", "shards", "lod", "encode"), "--workers", "0", "runs in this process"),
    (("normalize", "shards", "lod"), "--min-faces", "0", "filters nothing by face count"),
    (("normalize", "shards", "lod"), "--max-failed", "0", "exit 3 when any asset fails (the default)"),
    (("normalize", "shards", "lod"), "--max-failed", "-1", "documented: never fail the run"),
    (("shards",), "--seed", "0", "the default sampling seed"),
    (("shards",), "--seed", "-1", "any 64-bit signed integer seeds the VDF sampler (hashed with the id)"),
    (("shards",), "--levels", "0", "no octree levels: the finest grid is the base grid"),
    (("shards",), "--edge-fraction", "0", "the default: no points sampled on edges"),
    (("shards", "filters"), "--min-face-recall", "0", "a threshold that removes nothing"),
    (("shards", "filters"), "--min-face-precision", "0", "a threshold that removes nothing"),
    (("shards", "filters"), "--max-collision-rate", "0", "removes every asset with a vertex collision"),
    (("report",), "--sample", "0", "no randomly drawn gallery assets"),
    (("report",), "--worst", "0", "no worst-recall gallery assets"),
    (("report", "train-vae", "generate", "remesh"), "--seed", "0", "the default seed"),
    (("train-vae", "train-flow"), "--num-workers", "0", "the default: load in the training process"),
    (("generate", "remesh"), "--guidance", "0", "documented: guidance off"),
]
ALLOWED = {(cmd, option, value): reason for cmds, option, value, reason in _ALLOWED for cmd in cmds}


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _numeric(action: argparse.Action) -> bool:
    return isinstance(action.type, Number) or action.type in (int, float)


def _name(action: argparse.Action) -> str:
    return action.option_strings[-1] if action.option_strings else action.dest


def _placeholders(parser: argparse.ArgumentParser, tmp_path, skip: argparse.Action) -> list[str]:
    """The command line's required arguments, each a harmless value: the first choice, 1 for a number,
    otherwise a path that does not exist."""
    argv = []
    for a in parser._actions:
        if a is skip or isinstance(a, argparse._HelpAction) or not (a.required or not a.option_strings):
            continue
        value = (a.choices[0] if a.choices is not None else "1" if _numeric(a)
                 else str(tmp_path / "missing" / a.dest))
        argv += [value] if not a.option_strings else [a.option_strings[-1], value]
    return argv


CASES = [(cmd, _name(a), value) for cmd, p in _subparsers().items() for a in p._actions if _numeric(a)
         for value in VALUES]


def test_every_numeric_option_has_a_checked_type():
    plain = [(cmd, _name(a)) for cmd, p in _subparsers().items() for a in p._actions if a.type in (int, float)]
    assert plain == [], f"give these a type from pipeline.cli.options (whole, real, number_list, ...): {plain}"
    assert len(CASES) >= 4 * 60  # every subcommand's numeric options are walked
    assert set(ALLOWED) <= set(CASES), sorted(set(ALLOWED) - set(CASES))


@pytest.mark.parametrize("cmd,option,value", CASES)
def test_numeric_option(cmd, option, value, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = _subparsers()[cmd]
    action = next(a for a in parser._actions if _numeric(a) and _name(a) == option)
    argv = [cmd, *_placeholders(parser, tmp_path, action)]
    argv += [value] if not action.option_strings else [option, value]
    if (cmd, option, value) in ALLOWED:  # meaningful: the command runs on (and refuses) the missing paths
        try:
            main(argv)
        except SystemExit:
            pass
        assert "Traceback" not in capsys.readouterr().err
        return
    with pytest.raises(OptionValueError, match=f"{option} must be"):  # refused while parsing: before any work
        build_parser().parse_args(argv)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"lato {cmd}: error: {option} must be" in err and repr(value) in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())  # nothing written


def test_the_types_name_their_rule():
    assert whole(1)("7") == 7 and real(above=0)("2.5") == 2.5
    assert number_list(above=0)("0.5, 0.25,") == [0.5, 0.25] and number_list(above=0)("") == []
    with pytest.raises(OptionValueError, match=r"must be an integer in \[0, 16\] \(got '17'\)"):
        whole(0, 16)("17")
    with pytest.raises(OptionValueError, match=r"must be a finite number in \[0, 1\)"):
        real(0, below=1)("1")
    with pytest.raises(OptionValueError, match="whole numbers >= 1"):
        number_list(1, whole=True)("100,100.5")
    with pytest.raises(OptionValueError):
        whole(0)("1" + "0" * 400 + ".5")
    assert whole(0)("1" + "0" * 400) == 10 ** 400  # a huge integer is compared, not converted to a float


def test_parse_values_refuses_what_is_not_finite():
    assert parse_values("1,2.5", "--x") == [1.0, 2.5] and parse_values([0.5], "--x") == [0.5]
    for text in ("nan", "1,inf", "x"):
        with pytest.raises(ValueError, match="--x must be a comma-separated list of finite numbers"):
            parse_values(text, "--x")
    assert not math.isnan(parse_values("0", "--x")[0])
