"""What a new user reads first: `facelight --help` and each sub-command's `--help`."""
from __future__ import annotations

import argparse
import importlib

import pytest

from facelight_torch.cli import COMMANDS, main


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_every_subcommand_help_says_what_it_does_and_every_option(cmd, capsys) -> None:
    """`facelight CMD --help` exits 0, opens with what the command does (the line `facelight --help` lists for it)
    and has a help text for every option (argparse prints a bare flag otherwise)."""
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    first = COMMANDS[cmd][1]
    assert " ".join(out.split()).lower().count(first.lower()) == 1, out  # the description, wrapped
    parser = argparse.ArgumentParser()
    importlib.import_module(COMMANDS[cmd][0]).configure_parser(parser)
    bare = [a.option_strings or a.dest for a in parser._actions if not a.help and a.dest != "help"]
    assert bare == [], f"facelight {cmd}: options without help: {bare}"
