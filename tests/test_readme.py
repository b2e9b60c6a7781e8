"""The README states the format exactly as the code defines it, and the commands it promises exist."""

import re

from conftest import REPO
from pipeline.cli import build_parser
from pipeline.format.schema import format_doc


def test_readme_format_section_is_the_spec():
    text = (REPO / "README.md").read_text()
    section = re.search(r"<!-- format:begin.*?-->\n(.*?)\n<!-- format:end -->", text, re.S).group(1)
    assert section.strip() == format_doc().strip(), "README format section is stale: paste `lato format` output"


def test_readme_commands_exist():
    text = (REPO / "README.md").read_text()
    assert text.index("make shards") < 400 and text.index("make test") < 400
    commands = set(build_parser()._subparsers._group_actions[0].choices)
    for cmd in re.findall(r"`lato ([\w-]+)", text):
        assert cmd in commands, cmd
