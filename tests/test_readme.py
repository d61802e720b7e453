"""The README as written: its Python blocks run in a fresh interpreter, every option
of its command lines exists, and CI runs its test command."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from jaxdriver.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def command_lines() -> list[str]:
    """The README's indented command lines, continuation lines joined."""
    out = []
    for line in README.splitlines():
        if re.match(r"^    (jaxdriver|pip|python) ", line):
            out.append(line.strip())
        elif out and re.match(r"^ {8,}\[", line):
            out[-1] += " " + line.strip()
    return out


def test_python_blocks_run(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert len(blocks) >= 2
    code = "\n".join(blocks) + '\nprint("README blocks done")\n'
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "README blocks done" in out.stdout


def verbs() -> dict:
    return next(a for a in build_parser()._actions if isinstance(a.choices, dict)).choices


def test_command_lines_use_existing_options():
    subparsers = verbs()
    lines = [c for part in command_lines() for c in part.split(" && ")
             if c.startswith("jaxdriver ")]
    assert {line.split()[1] for line in lines} == set(subparsers)  # every verb, none unknown
    for line in lines:
        verb = line.split()[1]
        known = subparsers[verb]._option_string_actions
        for option in re.findall(r"--[A-Za-z][\w-]*", line):
            assert option in known, f"README: jaxdriver {verb} has no option {option}"


def test_ci_runs_the_readme_test_command():
    test_command = next(c for c in command_lines() if "pytest" in c)
    script = [line for line in (ROOT / ".ci/run").read_text().splitlines()
              if line.strip() and not line.startswith("#")]
    assert script[-1] == test_command


@pytest.mark.parametrize("verb", sorted(verbs()))
def test_every_option_has_help(verb):
    parser = verbs()[verb]
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"{verb} {action.option_strings[0]}: no help text"
