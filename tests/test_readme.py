"""The README's commands as a newcomer runs them, in the venv its quick start builds: every tool of
ours comes from that venv, every console script and flag exists, every Python snippet compiles,
and the self-contained ones run (the request examples and the SDK example against the shipped
default model)."""

import contextlib
import io
import re
import shlex
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest
import tomllib

from tests.conftest import LiveServer
from vadv2.service.settings import default_model_dir

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BIN = Path(sys.executable).parent  # the venv the tests run in: the README's .venv in CI
SCRIPTS = {
    **tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"],
    **tomllib.loads((ROOT / "clients" / "pyproject.toml").read_text())["project"]["scripts"],
}
# Programs a fresh shell would otherwise take from the system (which has no numpy, no Pillow, none
# of our commands), so the README names them in its venv: .venv/bin/<program>.
VENV_PROGRAMS = {"python", "python3", "pip", "pytest", "serve", "uvicorn", "locust", "torchrun", *SCRIPTS}
OPERATORS = {"&&", "||", ";", "&", "|"}
REDIRECTIONS = {">", ">>", "<", "<<"}
SHELL_WORDS = {"until", "while", "do", "done", "if", "then", "else", "fi"}


def blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```$", README, flags=re.M | re.S)


def without_heredocs(block: str) -> tuple[str, list[str]]:
    """A shell block's text with its heredoc bodies taken out, and those bodies."""
    lines, bodies = [], []
    rows = iter(block.splitlines())
    for line in rows:
        lines.append(line)
        heredoc = re.search(r"<<\s*'?(\w+)'?", line)
        if heredoc:
            body = []
            for row in rows:
                if row == heredoc.group(1):
                    break
                body.append(row)
            bodies.append("\n".join(body) + "\n")
    return "\n".join(lines), bodies


def commands(shell: str) -> list[list[str]]:
    """The simple commands of a shell text, as argument lists: continuation lines joined, comments
    dropped, split at && || ; & |, without redirections, leading VAR=value assignments and loop
    keywords."""
    found = []
    for line in shell.replace("\\\n", " ").splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        argv: list[str] = []
        tokens = iter(lexer)
        for token in tokens:
            if token in OPERATORS:
                found.append(argv)
                argv = []
            elif token in REDIRECTIONS:
                next(tokens)  # the file the redirection names
            elif argv or not (re.match(r"^\w+=", token) or token in SHELL_WORDS):
                argv.append(token)
        found.append(argv)
    return [argv for argv in found if argv]


BASH = [without_heredocs(block) for block in blocks("bash")]
COMMANDS = [argv for shell, _ in BASH for argv in commands(shell)]
OURS = [argv for argv in COMMANDS if Path(argv[0]).name in SCRIPTS]


def help_text(argv: list[str]) -> str:
    """`--help` of the command (and subcommand) argv starts, as its installed entry point prints it."""
    name = argv[0].removeprefix(".venv/bin/")
    main = entry_points(group="console_scripts")[name].load()

    def run(*args: str) -> str:
        out = io.StringIO()
        old_argv, sys.argv = sys.argv, [name, *args, "--help"]
        try:
            with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
                main()
        finally:
            sys.argv = old_argv
        return out.getvalue()

    text = run()
    # A subcommand: argparse writes them as {a,b,c} ... in the usage line.
    if len(argv) > 1 and re.search(
        rf"\{{[^}}]*(?<![\w-]){re.escape(argv[1])}(?![\w-])[^}}]*\}} \.\.\.", text
    ):
        return run(argv[1])
    return text


def test_the_readme_has_what_this_test_reads():
    assert len(BASH) >= 8 and len(OURS) >= 15
    assert {Path(argv[0]).name for argv in OURS} >= {
        "vadv2-serve",
        "vadv2-data",
        "vadv2-train",
        "vadv2-eval",
        "vadv2-export",
        "vadv2-loadtest",
    }


def test_every_tool_of_ours_runs_from_the_readme_venv():
    wrong = [
        " ".join(argv)
        for argv in COMMANDS
        if Path(argv[0]).name in VENV_PROGRAMS
        and argv[0] != f".venv/bin/{Path(argv[0]).name}"
        and argv[:3] != ["python3", "-m", "venv"]  # the command that makes the venv
    ]
    assert not wrong, "not from .venv/bin: " + "; ".join(wrong)


def test_every_script_and_file_a_command_names_exists():
    for argv in COMMANDS:
        name = Path(argv[0]).name
        if name in SCRIPTS:
            assert (BIN / name).is_file(), f"{name} is not installed in {BIN}"
        elif "/" in argv[0] and not argv[0].startswith(".venv/bin/"):
            assert (ROOT / argv[0]).is_file(), argv[0]


@pytest.mark.parametrize("argv", OURS, ids=[" ".join(argv[:3]) for argv in OURS])
def test_every_flag_a_command_uses_is_in_its_help(argv):
    flags = [token.split("=")[0] for token in argv[1:] if token.startswith("--")]
    if not flags:
        return
    text = help_text(argv)
    missing = [f for f in flags if not re.search(rf"(?<![\w-]){re.escape(f)}(?![\w-])", text)]
    assert not missing, f"{argv[0]}: {missing} not in its --help"


def test_ci_runs_the_readme_test_command_verbatim():
    test_block = next(shell for shell, _ in BASH if "pytest" in shell)
    install_and_test = test_block.strip().split(" && ", 1)[1]  # after "python3 -m venv .venv"
    assert install_and_test in (ROOT / ".ci" / "run").read_text()


def test_every_python_snippet_compiles():
    snippets = blocks("python") + [body for _, bodies in BASH for body in bodies]
    assert len(snippets) >= 3
    for source in snippets:
        compile(source, "README.md", "exec")


@pytest.fixture(scope="module")
def default_server():
    """vadv2-serve with the shipped default model, the one the README's examples are written for."""
    server = LiveServer(default_model_dir())
    yield server
    server.stop()


def run_python(source: str) -> str:
    result = subprocess.run(
        [str(BIN / "python"), "-"], input=source, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_the_request_examples_plan_on_the_default_model(default_server):
    examples = [(shell, bodies[0]) for shell, bodies in BASH if bodies and "/plan" in shell]
    assert len(examples) == 2
    for shell, body in examples:
        curl = next(argv for argv in commands(shell) if argv[0] == "curl")
        url = urlparse("http://" + next(a for a in curl if a.startswith("localhost:")))
        header = curl[curl.index("-H") + 1].split(": ", 1)
        response = httpx.post(
            default_server.url + url.path,
            content=run_python(body),
            headers={header[0]: header[1]},
            timeout=60,
        )
        assert response.status_code == 200, response.text
        assert response.json()["trajectories"]


def test_the_sdk_example_runs(default_server):
    (example,) = [b for b in blocks("python") if "PlannerClient(" in b]
    assert "http://127.0.0.1:8000" in example
    run_python(example.replace("http://127.0.0.1:8000", default_server.url))
