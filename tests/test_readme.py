"""The README's commands are the contract with a new user: CI must run exactly the README's test command."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _fenced_command(section: str) -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(rf"^## {section}\s*\n+```bash\n(.+?)\n```", text, flags=re.M | re.S)
    assert m, f"README has no '## {section}' section with a bash block"
    return m.group(1).strip()


def test_ci_runs_the_readme_test_command():
    cmd = _fenced_command("Test")
    ci = (ROOT / ".ci" / "run").read_text()
    assert cmd in ci.splitlines(), f"the README's test command {cmd!r} is not a line of .ci/run"


def test_readme_has_install_and_run_commands():
    assert "pip install" in _fenced_command("Install")
    assert _fenced_command("Run").startswith("aniformer ")
