"""The README is the contract with a new user: CI runs exactly its test command, it stays short, its API table is
the package's public API, and every file it or the design docs cite exists."""

import pathlib
import re

import aniformer_kernels

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_README_LINES = 220


def _fenced_command(section: str) -> str:
    text = README.read_text()
    m = re.search(rf"^## {section}\s*\n+```bash\n(.+?)\n```", text, flags=re.M | re.S)
    assert m, f"README has no '## {section}' section with a bash block"
    return m.group(1).strip()


def _section(name: str) -> str:
    text = README.read_text()
    m = re.search(rf"^## {name}\s*\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert m, f"README has no '## {name}' section"
    return m.group(1)


def test_ci_runs_the_readme_test_command():
    cmd = _fenced_command("Test")
    ci = (ROOT / ".ci" / "run").read_text()
    assert cmd in ci.splitlines(), f"the README's test command {cmd!r} is not a line of .ci/run"


def test_readme_has_install_and_run_commands():
    assert "pip install" in _fenced_command("Install")
    assert _fenced_command("Run").startswith("aniformer ")


def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines (at most {MAX_README_LINES})"


def test_api_table_is_the_public_api():
    api = _section("API")
    rows = [line for line in api.splitlines() if line.startswith("| `")]
    documented = set()
    for row in rows:
        first_cell = row.split("|")[1]
        documented |= {re.match(r"\w+", name).group(0) for name in re.findall(r"`([^`]+)`", first_cell)}
    exported = set(aniformer_kernels.__all__)
    assert documented <= exported, f"the API table lists names the package does not export: {documented - exported}"
    for name in documented:
        assert hasattr(aniformer_kernels, name), name
    missing = {name for name in exported if f"`{name}" not in api and f".{name}`" not in api}
    assert not missing, f"exported but not documented in the README's API section: {missing}"


def _cited_paths(text: str):
    """Relative paths a markdown file cites: link targets and backticked paths under bench/results/."""
    for target in re.findall(r"\]\(([^)#\s]+)", text):
        if "://" not in target:
            yield target
    yield from re.findall(r"`(bench/results/[^`\s]+)`", text)


def test_cited_files_exist():
    docs = [README, ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
    assert (ROOT / "docs").is_dir() and len(docs) > 3, "docs/ holds the design notes"
    missing = []
    for doc in docs:
        for rel in _cited_paths(doc.read_text()):
            base = ROOT if rel.startswith("bench/") or doc == README else doc.parent
            if not (base / rel).exists():
                missing.append(f"{doc.relative_to(ROOT)}: {rel}")
    assert not missing, "cited files that do not exist:\n" + "\n".join(missing)


def test_the_patch_example_runs_as_written(capsys):
    """The README's `patch(model)` example, executed as printed (on a CPU here): it patches 20 blocks, prints the
    summary and the count (the first forward then prints its layout plan), and the output has the stated shape."""
    text = README.read_text()
    start = text.index("### 1. `patch(model)`")
    code = re.search(r"```python\n(.*?)```", text[start:], re.S).group(1)
    scope = {}
    exec(compile(code, "README.md (patch example)", "exec"), scope)
    printed = capsys.readouterr().out
    lines = [line.strip() for line in printed.splitlines()]
    assert "patch: replaced 20 blocks" in lines and "20" in lines and "left as is: 0" in lines, printed[-500:]
    assert tuple(scope["animated"].shape) == (2, 3, 400, 3)
