"""The command lines as a script sees them (issue 15 item 6): versions, help on every option,
``--json FILE|-`` the same everywhere, and ``companion run`` refusing to fly the example's field."""

import json
import subprocess

from companion import __version__
from companion.__main__ import build_parser as companion_parser
from companion.cli import write_json
from sitl.__main__ import build_parser as sitl_parser
from tests.scripted import console_script


def run(*argv):
    return subprocess.run(list(argv), capture_output=True, text=True, timeout=60)


def test_both_commands_say_their_version():
    for name, module in (("companion", "companion"), ("companion-sitl", "sitl")):
        r = run(*console_script(name, module), "--version")
        assert r.returncode == 0 and r.stdout.split() == [name, __version__], (r.stdout, r.stderr)


def test_companion_run_without_a_config_refuses_to_start_and_says_why():
    r = run(*console_script("companion", "companion"), "run")
    assert r.returncode == 2
    assert "--config is required" in r.stderr and "55 N, 37 E" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_every_option_has_help():
    missing = []
    for parser in (companion_parser(), sitl_parser()):
        for group in parser._subparsers._group_actions:
            for name, sub in group.choices.items():
                missing += [(name, a.option_strings) for a in sub._actions
                            if a.option_strings and a.help is None]
    assert not missing, missing


def test_json_goes_to_a_file_or_to_stdout_for_a_dash(tmp_path, capsys):
    write_json(tmp_path / "out.json", {"a": 1})
    assert json.loads((tmp_path / "out.json").read_text()) == {"a": 1}
    write_json("-", {"b": [2]})
    assert json.loads(capsys.readouterr().out) == {"b": [2]}
