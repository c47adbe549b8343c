"""The README's two commands: `.ci/run` runs the test one verbatim, and both make their own venv."""
from __future__ import annotations

import re

from conftest import REPO


def sh_blocks(text: str) -> list:
    return [b.strip() for b in re.findall(r"```sh\n(.*?)```", text, re.S)]


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    install, tests = sh_blocks((REPO / "README.md").read_text())[:2]
    ci = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert ci[-1] == tests, (ci[-1], tests)
    for command in (install, tests):  # PEP 668 systems refuse pip outside a virtual environment
        assert command.startswith("python3 -m venv .venv && .venv/bin/pip install "), command
        assert "python3 -m pip" not in command
    assert install.endswith(".venv/bin/s2m demo")


def test_demo_output_folder_is_ignored() -> None:
    assert "/s2m-demo/" in (REPO / ".gitignore").read_text().splitlines()
