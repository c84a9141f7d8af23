"""Every `mac` command and option has help, and the help shows its words: Rich markup eats an unescaped
`[env]`, so a bracketed word in an option's help must reach the rendered `--help`."""

from __future__ import annotations

import re

import typer
from typer.testing import CliRunner

from mac.cli import app


def _commands(group, prefix=()):
    for name, cmd in group.commands.items():
        yield (*prefix, name), cmd
        if hasattr(cmd, "commands"):  # a command group
            yield from _commands(cmd, (*prefix, name))


def test_every_option_has_help_and_its_bracketed_words_survive():
    root = typer.main.get_command(app)
    runner = CliRunner()
    seen, lost = 0, []
    for path, cmd in _commands(root):
        result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
        assert result.exit_code == 0, (path, result.output)
        shown = " ".join(result.output.split())
        assert cmd.help or cmd.short_help, f"mac {' '.join(path)} has no help"
        for p in cmd.params:
            if p.param_type_name != "option" or p.hidden or p.name == "help":
                continue
            assert p.help, f"mac {' '.join(path)} {p.opts[0]} has no help"
            for word in re.findall(r"\\?\[[a-z_]+\]", p.help):
                seen += 1
                if word.lstrip("\\") not in shown:
                    lost.append(f"mac {' '.join(path)} {p.opts[0]}: {word}")
    assert not lost, f"lost from --help (escape them: \\[...]): {lost}"
    assert seen >= 4  # the config options name their sections
