"""The documentation runs: every Python example of the README and docs/, the command lines marked
runnable, every option of every command documented, and the notes' anchors that code cites."""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from nfcodec.cli import cli
from nfcodec.media import read_frames

from .conftest import BBB_CALM, encode_frames

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
#: The pages whose Python examples run (the notes hold measurements, not examples).
EXAMPLE_PAGES = (README, DOCS / "api.md", DOCS / "adapters.md")
#: A command-line example the tests run is marked by this line just above its block.
RUNNABLE = "<!-- runnable -->"


def code_blocks(page: Path, language: str, marked: bool = False) -> list[str]:
    """The ``language`` fenced blocks of ``page``; with ``marked``, only those under :data:`RUNNABLE`."""
    prefix = re.escape(RUNNABLE + "\n") if marked else ""
    return re.findall(rf"{prefix}```{language}\n(.*?)```", page.read_text(), re.S)


def command_lines(script: str) -> list[list[str]]:
    """The ``nfcodec`` invocations of a shell block, each split into words (after ``nfcodec``),
    including those inside pipes; continuation lines joined and comments dropped."""
    commands = []
    for line in script.replace("\\\n", " ").splitlines():
        for part in line.split("|"):
            words = shlex.split(part, comments=True)
            if words[:1] == ["nfcodec"]:
                commands.append(words[1:])
    return commands


@pytest.fixture(scope="module")
def docs_dir(tmp_path_factory) -> Path:
    """A directory laid out as after the README's set-up: the calm sample, a 50-frame stream of it
    (small and quickly trained) where the set-up writes it, and the results table."""
    root = tmp_path_factory.mktemp("docs")
    (root / "samples").mkdir()
    shutil.copy(BBB_CALM, root / "samples" / BBB_CALM.name)
    encode_frames(root / "samples" / "bbb_calm_128x72.nfv", list(read_frames(str(BBB_CALM), (32, 18))),
                  iframe_iterations=20, pframe_iterations=2, keyint=25)
    (root / "benchmarks" / "results").mkdir(parents=True)
    shutil.copy(ROOT / "benchmarks" / "results" / "rd.csv", root / "benchmarks" / "results" / "rd.csv")
    return root


@pytest.fixture
def workdir(docs_dir, tmp_path, monkeypatch) -> Path:
    """A fresh current directory for one test, seeing :func:`docs_dir`'s samples and results."""
    for name in ("samples", "benchmarks"):
        (tmp_path / name).symlink_to(docs_dir / name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.slow  # each page encodes a few frames: about 10 s of CPU a page
@pytest.mark.parametrize("page", EXAMPLE_PAGES, ids=lambda page: page.name)
def test_python_examples_run(page, workdir):
    examples = code_blocks(page, "python")
    assert examples, f"{page.name} has no Python examples"
    for number, code in enumerate(examples, 1):
        exec(compile(code, f"{page.name}, example {number}", "exec"), {})


@pytest.mark.slow  # an encode, two plays and a plot, in-process
def test_runnable_command_lines_run(workdir):
    """The blocks of docs/cli.md marked runnable, in order, in-process (each line is one command)."""
    scripts = code_blocks(DOCS / "cli.md", "sh", marked=True)
    assert len(scripts) >= 4
    for script in scripts:
        for words in command_lines(script):
            result = CliRunner().invoke(cli, words)
            assert result.exit_code == 0, f"nfcodec {shlex.join(words)}: {result.output}"
    assert (workdir / "draft.nfv").exists() and (workdir / "rd_calm.png").exists()


def all_commands(group: click.Group, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], click.Command]:
    """Every command under ``group``, by its words (("bench", "rd"), ...)."""
    found: dict[tuple[str, ...], click.Command] = {}
    for name, command in group.commands.items():
        found[(*path, name)] = command
        if isinstance(command, click.Group):
            found.update(all_commands(command, (*path, name)))
    return found


def test_every_option_of_every_command_is_documented():
    reference = (DOCS / "cli.md").read_text()
    missing = [f"nfcodec {' '.join(words)} {opt}" for words, command in all_commands(cli).items()
               for param in command.params if isinstance(param, click.Option)
               for opt in param.opts if f"`{opt}" not in reference]
    assert not missing, f"docs/cli.md does not name: {missing}"


def test_every_command_line_in_the_docs_uses_real_options():
    """Each ``nfcodec ...`` line of every page (runnable or not) names a command and options that exist."""
    commands = all_commands(cli)
    pages = [README, *sorted(DOCS.glob("*.md"))]
    for page in pages:
        for script in code_blocks(page, "sh"):
            for words in command_lines(script):
                depth = 2 if words[0] == "bench" else 1
                command = commands.get(tuple(words[:depth]))
                assert command is not None, f"{page.name}: no command 'nfcodec {' '.join(words[:depth])}'"
                known = {opt for param in command.params for opt in param.opts} | {"-h", "--help"}
                used = {word for word in words[depth:] if word.startswith("-") and word != "-"}
                assert used <= known, f"{page.name}: nfcodec {' '.join(words[:depth])} has no {used - known}"


def test_adapter_pipes_are_the_ones_the_readme_runs():
    """docs/adapters.md repeats the README's pipes, which tests/test_adapters.py runs with ffmpeg."""
    (pipes,) = code_blocks(DOCS / "adapters.md", "sh")
    assert pipes in code_blocks(README, "sh")


def test_anchors_that_code_cites_exist():
    """A comment citing an anchor of a docs page (docs/notes.md, then #NAME) names one the page has."""
    cited = {}
    for source in [*(ROOT / "nfcodec").rglob("*.py"), *(ROOT / "tests").rglob("*.py"), *(ROOT / "benchmarks").rglob("*.py")]:
        for page, anchor in re.findall(r"docs/(\w[\w-]*\.md)#([\w.-]+)", source.read_text()):
            cited.setdefault((page, anchor), source.name)
    for (page, anchor), source in cited.items():
        text = (DOCS / page).read_text()
        assert f'<a id="{anchor}"></a>' in text, f"{source} cites {page}#{anchor}, which has no such anchor"


def test_readme_is_a_page():
    assert len(README.read_text().splitlines()) <= 300
