"""The project's pages as a newcomer reads them: the README, docs/, the model card and the changelog.
Their commands run in the venv the quick start builds: every tool of ours comes from that venv,
every console script, file and flag exists, every Python snippet compiles, and the self-contained
ones run (the request, SDK and gRPC examples against the shipped default model). Every
relative link and anchor points at something that exists, and no page speaks of how it was made
(work sessions, issue numbers). Each test is parametrised by page, so a failure names it."""

import contextlib
import functools
import io
import re
import shlex
import subprocess
import sys
import textwrap
from html.parser import HTMLParser
from importlib.metadata import entry_points
from pathlib import Path
from urllib.parse import unquote, urlparse, urlsplit

import httpx
import markdown
import pytest
import tomllib

from tests.conftest import LiveServer
from vadv2.service.settings import default_model_dir

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv the tests run in: the README's .venv in CI
SCRIPTS = {
    **tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"],
    **tomllib.loads((ROOT / "clients" / "pyproject.toml").read_text())["project"]["scripts"],
}
# Programs a fresh shell would otherwise take from the system (which has no numpy, no Pillow, none
# of our commands), so the pages name them in its venv: .venv/bin/<program>.
VENV_PROGRAMS = {
    *("python", "python3", "pip", "pytest", "serve", "uvicorn", "locust", "torchrun"),
    *("ruff", "lint-imports", "mkdocs", *SCRIPTS),
}
OPERATORS = {"&&", "||", ";", "&", "|"}
REDIRECTIONS = {">", ">>", "<", "<<"}
SHELL_WORDS = {"until", "while", "do", "done", "if", "then", "else", "fi"}

CANDIDATES = ["README.md", *sorted(f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md"))]
CANDIDATES += ["models/default/MODEL_CARD.md", "CHANGELOG.md"]
PAGES = {name: (ROOT / name).read_text() for name in CANDIDATES if (ROOT / name).is_file()}
# The changelog is history: the commands it quotes ran then, so only its links are checked.
HISTORY = {"CHANGELOG.md"}
DOCS = {name: text for name, text in PAGES.items() if name not in HISTORY}


def blocks(text: str, language: str) -> list[str]:
    """The fenced code blocks of one language, indented ones (in a list item) included, dedented."""
    found = re.findall(rf"^([ \t]*)```{language}\n(.*?)^\1```[ \t]*$", text, flags=re.M | re.S)
    return [textwrap.dedent(body) for _, body in found]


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


BASH = {name: [without_heredocs(b) for b in blocks(text, "(?:bash|sh|shell)")] for name, text in DOCS.items()}
PYTHON = {name: blocks(text, "(?:python|py)") for name, text in DOCS.items()}
COMMANDS = {name: [argv for shell, _ in bash for argv in commands(shell)] for name, bash in BASH.items()}
OURS = [(name, argv) for name, found in COMMANDS.items() for argv in found if Path(argv[0]).name in SCRIPTS]
# The self-contained examples: a heredoc writes the /plan request body, or the SDK plans.
REQUESTS = [
    (name, shell, bodies[0])
    for name, bash in BASH.items()
    for shell, bodies in bash
    if bodies and "/plan" in shell
]
SDK = [(name, block) for name, found in PYTHON.items() for block in found if "PlannerClient(" in block]
GRPC = [(name, block) for name, found in PYTHON.items() for block in found if "127.0.0.1:8001" in block]


def numbered(items: list[tuple]) -> list[str]:
    """Test ids: the page, and which of its examples."""
    return [f"{name}#{sum(n == name for n, *_ in items[:i]) + 1}" for i, (name, *_) in enumerate(items)]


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


def test_the_pages_have_what_this_test_reads():
    assert {"README.md", "docs/index.md", "docs/development.md"} <= set(PAGES)
    assert sum(map(len, BASH.values())) >= 8 and len(OURS) >= 15
    assert {Path(argv[0]).name for _, argv in OURS} >= {
        "vadv2-serve",
        "vadv2-data",
        "vadv2-train",
        "vadv2-eval",
        "vadv2-export",
        "vadv2-loadtest",
    }
    assert sum(map(len, PYTHON.values())) >= 3 and len(REQUESTS) >= 2 and SDK and GRPC


@pytest.mark.parametrize("page", DOCS)
def test_every_tool_of_ours_runs_from_the_venv(page):
    wrong = [
        " ".join(argv)
        for argv in COMMANDS[page]
        if Path(argv[0]).name in VENV_PROGRAMS
        and argv[0] != f".venv/bin/{Path(argv[0]).name}"
        and argv[:3] != ["python3", "-m", "venv"]  # the command that makes the venv
    ]
    assert not wrong, f"{page}: not from .venv/bin: " + "; ".join(wrong)


@pytest.mark.parametrize("page", DOCS)
def test_every_script_and_file_a_command_names_exists(page):
    for argv in COMMANDS[page]:
        name = Path(argv[0]).name
        if name in SCRIPTS:
            assert (BIN / name).is_file(), f"{page}: {name} is not installed in {BIN}"
        elif "/" in argv[0] and not argv[0].startswith(".venv/bin/"):
            assert (ROOT / argv[0]).is_file(), f"{page}: {argv[0]}"


@pytest.mark.parametrize(("page", "argv"), OURS, ids=[f"{page}: {' '.join(argv[:3])}" for page, argv in OURS])
def test_every_flag_a_command_uses_is_in_its_help(page, argv):
    flags = [token.split("=")[0] for token in argv[1:] if token.startswith("--")]
    if not flags:
        return
    text = help_text(argv)
    missing = [f for f in flags if not re.search(rf"(?<![\w-]){re.escape(f)}(?![\w-])", text)]
    assert not missing, f"{page}: {argv[0]}: {missing} not in its --help"


def test_ci_runs_the_readme_test_command_verbatim():
    test_block = next(shell for shell, _ in BASH["README.md"] if "pytest" in shell)
    install_and_test = test_block.strip().split(" && ", 1)[1]  # after "python3 -m venv .venv"
    assert install_and_test in (ROOT / ".ci" / "run").read_text()


@pytest.mark.parametrize("page", DOCS)
def test_every_python_snippet_compiles(page):
    for source in PYTHON[page] + [body for _, bodies in BASH[page] for body in bodies]:
        compile(source, page, "exec")


@pytest.fixture(scope="module")
def default_server():
    """vadv2-serve with the shipped default model, the one the pages' examples are written for."""
    server = LiveServer(default_model_dir())
    yield server
    server.stop()


def run_python(source: str) -> str:
    result = subprocess.run(
        [str(BIN / "python"), "-"], input=source, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


@pytest.mark.parametrize(("page", "shell", "body"), REQUESTS, ids=numbered(REQUESTS))
def test_the_request_examples_plan_on_the_default_model(default_server, page, shell, body):
    curl = next(argv for argv in commands(shell) if argv[0] == "curl")
    url = urlparse("http://" + next(a for a in curl if a.startswith("localhost:")))
    header = curl[curl.index("-H") + 1].split(": ", 1)
    response = httpx.post(
        default_server.url + url.path,
        content=run_python(body),
        headers={header[0]: header[1]},
        timeout=60,
    )
    assert response.status_code == 200, f"{page}: {response.text}"
    assert response.json()["trajectories"]


@pytest.mark.parametrize(("page", "example"), SDK, ids=numbered(SDK))
def test_the_sdk_examples_run(default_server, page, example):
    assert "http://127.0.0.1:8000" in example, page
    run_python(example.replace("http://127.0.0.1:8000", default_server.url))


@pytest.mark.parametrize(("page", "example"), GRPC, ids=numbered(GRPC))
def test_the_grpc_examples_run(default_server, page, example):
    run_python(example.replace("127.0.0.1:8001", default_server.grpc_url))


class Rendered(HTMLParser):
    """What MkDocs (and GitHub) make of a page: its links and pictures, and the ids (anchors) of its
    headings, rendered by Markdown's own toc extension as MkDocs does, so the slugs are MkDocs'."""

    def __init__(self, text: str):
        super().__init__()
        self.links: list[str] = []
        self.anchors: set[str] = set()
        self.feed(markdown.markdown(text, extensions=["toc", "tables", "fenced_code"]))

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.anchors.update(attrs[key] for key in ("id", "name") if attrs.get(key))
        if tag in ("a", "img") and attrs.get("href" if tag == "a" else "src"):
            self.links.append(attrs["href" if tag == "a" else "src"])


@functools.cache
def rendered(path: Path) -> Rendered:
    return Rendered(path.read_text())


@pytest.mark.parametrize("page", PAGES)
def test_every_relative_link_and_anchor_exists(page):
    broken = []
    for link in rendered(ROOT / page).links:
        parts = urlsplit(link)
        if parts.scheme or parts.netloc:
            continue  # another site
        if link.startswith("/"):
            broken.append(f"{link} (absolute: GitHub and MkDocs read it differently)")
            continue
        target = ((ROOT / page).parent / unquote(parts.path)).resolve() if parts.path else ROOT / page
        if not target.exists() or ROOT not in (target, *target.parents):
            broken.append(f"{link} (no such file in the repository)")
        elif parts.fragment and target.suffix == ".md" and parts.fragment not in rendered(target).anchors:
            broken.append(f"{link} (no heading with that anchor in {target.relative_to(ROOT)})")
    assert not broken, f"{page}: " + "; ".join(broken)


# How a page was made is not what it says: no work sessions, no issue numbers.
MAKING_OF = re.compile(r"\bsession\s+\d+|\bissue\s+#?\d+|\(issue", re.I)


@pytest.mark.parametrize("page", DOCS)
def test_no_page_speaks_of_sessions_or_issues(page):
    found = [m.group(0) for m in MAKING_OF.finditer(PAGES[page])]
    assert not found, f"{page}: {found}"
