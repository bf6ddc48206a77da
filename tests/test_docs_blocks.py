"""Every code block of README.md and docs/*.md runs as a reader would run it.

``python`` blocks are executed in order, one fresh namespace per page (a block that continues an earlier one uses
its names), from a working directory laid out like a checkout: the repository's ``data/``, ``examples/`` and
``benchmarks/`` are there (so ``"data/graf1.jpg"`` resolves as it does for a user in their clone) and ``../shared``
is the shared data folder beside it. Files a block writes land in that temporary folder, not in the repository.
A traceback points at the line of the markdown page.

``bash`` blocks pass ``bash -n``, and every command in them is checked against the real parser without the long
work: ``kornia-lk align`` lines whose input files exist are run; other ``kornia-lk`` lines are parsed by
:func:`kornia_lk.cli.build_parser` (``train`` by LightningCLI with ``--print_config``); ``python SCRIPT ...``
lines are parsed by the script's own ``main`` (stopped right after its ``parse_args``); ``make TARGET`` names a
target of the Makefile. A ``text`` block that is a synopsis (``kornia-lk COMMAND ...``) names exactly the options
of the command's parser, and every option of every subcommand is named on some page.

A block is skipped (it must still compile) when the page says so right before it, with the reason::

    <!-- docs-test: skip (trains for 18 minutes) -->

or when it reads ``../shared/data`` and that folder is absent. A block that fails on a name defined by a skipped
block of its page is skipped too, naming both.
"""

from __future__ import annotations

import argparse
import builtins
import importlib.util
import re
import shlex
import subprocess
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import torch

from kornia_lk.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: What a checkout holds that the pages' code reads (linked into the working directory).
CHECKOUT = ("data", "examples", "benchmarks", "kornia_lk", "pyproject.toml", "Makefile")

LANGUAGES = {"python": "python", "py": "python", "bash": "bash", "sh": "bash", "shell": "bash", "text": "text"}
FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`\s]*)[^`]*$")
MARKER = re.compile(r"<!--\s*docs-test:\s*(?P<body>.*?)\s*-->", re.S)
SKIP = re.compile(r"skip\s*\((?P<reason>[^()]*\S[^()]*)\)")
SHARED_DATA = re.compile(r"\.\./shared/data\b")


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # the line of the opening fence, 1-based
    language: str
    source: str
    skip: str | None

    @property
    def name(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def extract(page: Path) -> tuple[list[Block], list[str]]:
    """The page's python, bash and synopsis blocks, and the problems of its ``docs-test`` markers."""
    lines = page.read_text(encoding="utf-8").splitlines()
    blocks: list[Block] = []
    problems: list[str] = []
    used: set[int] = set()
    index = 0
    while index < len(lines):
        opening = FENCE.match(lines[index])
        if opening is None:
            index += 1
            continue
        indent, fence = opening["indent"], opening["fence"]
        end = index + 1
        while end < len(lines) and not re.match(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}\s*$", lines[end]):
            end += 1
        body = [line[len(indent) :] if line.startswith(indent) else line.lstrip() for line in lines[index + 1 : end]]
        before = index - 1
        while before >= 0 and not lines[before].strip():
            before -= 1
        marker = MARKER.search(lines[before]) if before >= 0 else None
        skip = None
        if marker is not None:
            used.add(before)
            found = SKIP.fullmatch(marker["body"])
            if found is None:
                problems.append(f"line {before + 1}: unknown docs-test marker {marker[0]!r} (expected 'skip (reason)')")
            else:
                skip = found["reason"].strip()
        language = LANGUAGES.get(opening["info"].lower())
        if language == "text" and not "\n".join(body).lstrip().startswith("kornia-lk "):
            language = None  # plain text; a synopsis of a command is checked
        if language is not None:
            blocks.append(Block(page, index + 1, language, "\n".join(body) + "\n", skip))
        elif marker is not None:
            problems.append(f"line {before + 1}: a docs-test marker before a {opening['info'] or 'plain'} block")
        index = end + 1
    marked = {i for i, line in enumerate(lines) if MARKER.search(line)}
    for stray in sorted(marked - used):
        problems.append(f"line {stray + 1}: a docs-test marker that precedes no code block")
    return blocks, problems


BLOCKS = [block for page in PAGES for block in extract(page)[0]]


# -- the checkout-like working directory --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tmp/checkout`` with the repository's data, examples, ... linked in, and ``tmp/shared`` when present."""
    base = tmp_path_factory.mktemp("docs")
    checkout = base / "checkout"
    checkout.mkdir()
    for name in CHECKOUT:
        if (ROOT / name).exists():
            (checkout / name).symlink_to(ROOT / name)
    if SHARED.is_dir():
        (base / "shared").symlink_to(SHARED)
    return checkout


@dataclass
class PageRun:
    """One page's namespace and how far its python blocks have run."""

    module: types.ModuleType
    done: int = 0
    failed: Block | None = None
    skipped: list[Block] = field(default_factory=list)


_RUNS: dict[Path, PageRun] = {}


def _skip_reason(block: Block) -> str | None:
    if block.skip is not None:
        return f"marked in the page: {block.skip}"
    if SHARED_DATA.search(block.source) and not (SHARED / "data").is_dir():
        return f"needs {SHARED / 'data'}, which is absent"
    return None


def _execute(block: Block, run: PageRun) -> None:
    """Run one python block in the page's namespace; raises what the block raises, skips as documented above."""
    code = compile("\n" * block.line + block.source, str(block.page), "exec")  # tracebacks name the page's lines
    reason = _skip_reason(block)
    if reason is not None:
        run.skipped.append(block)
        pytest.skip(f"{block.name}: {reason} (compiled, not run)")
    torch.manual_seed(0)
    sys.modules[run.module.__name__] = run.module
    try:
        exec(code, run.module.__dict__)
    except NameError as error:
        if run.skipped:
            run.skipped.append(block)
            where = ", ".join(b.name for b in run.skipped[:-1])
            pytest.skip(f"{block.name}: {error} (a name from the skipped block {where})")
        raise
    finally:
        sys.modules.pop(run.module.__name__, None)


@pytest.mark.parametrize("block", [b for b in BLOCKS if b.language == "python"], ids=lambda b: b.name)
def test_python_block(block: Block, workspace: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(workspace)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    run = _RUNS.setdefault(block.page, PageRun(types.ModuleType(f"docs_{block.page.stem.replace('-', '_')}")))
    run.module.__dict__.setdefault("__builtins__", builtins)
    earlier = [b for b in BLOCKS if b.page == block.page and b.language == "python" and b.line < block.line]
    for previous in earlier[run.done :]:  # when selected alone (-k), the blocks before it run first
        try:
            _execute(previous, run)
        except pytest.skip.Exception:
            pass
        except Exception:
            run.failed = previous
        run.done += 1
        if run.failed is not None:
            break
    if run.failed is not None:
        pytest.skip(f"{block.name}: an earlier block of the page failed ({run.failed.name})")
    run.done = len(earlier) + 1
    try:
        _execute(block, run)
    except pytest.skip.Exception:
        raise
    except Exception:
        run.failed = block
        raise


# -- bash blocks --------------------------------------------------------------------------------------------------
def commands(source: str) -> list[list[str]]:
    """The block's commands as argument lists: ``\\`` continuations joined, comments dropped, ``NAME=value`` lines
    remembered and ``$NAME`` expanded in the lines after them."""
    variables: dict[str, str] = {}
    result = []
    for line in source.replace("\\\n", " ").splitlines():
        line = re.sub(r"\$\{?(\w+)\}?", lambda m: variables.get(m[1], m[0]), line)
        words = shlex.split(line, comments=True)
        if len(words) == 1 and re.fullmatch(r"\w+=.*", words[0]):
            name, value = words[0].split("=", 1)
            variables[name] = value
        elif words:
            result.append(words)
    return result


class _Parsed(Exception):
    pass


def _check_script(script: Path, arguments: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """Parse ``arguments`` with the script's own ``main``, stopping right after its ``parse_args``."""
    assert script.is_file(), f"no script {script}"
    spec = importlib.util.spec_from_file_location(f"docs_script_{script.stem}", script)
    assert spec is not None and spec.loader is not None
    original = argparse.ArgumentParser.parse_args

    def parse_args(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> argparse.Namespace:
        raise _Parsed(original(self, args, namespace))

    with monkeypatch.context() as patch:
        patch.syspath_prepend(str(script.parent))  # as python puts the script's folder first
        module = importlib.util.module_from_spec(spec)
        patch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up
        spec.loader.exec_module(module)
        patch.setattr(argparse.ArgumentParser, "parse_args", parse_args)
        with pytest.raises(_Parsed):
            module.main(arguments)


def _check_kornia_lk(arguments: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    if arguments[:1] == ["train"]:
        check = arguments if "--print_config" in arguments else [*arguments, "--print_config"]
        assert main(check) == 0, capsys.readouterr().err
        return
    args = build_parser().parse_args(arguments)  # a bad option raises CliError with the parser's message
    inputs = [getattr(args, name) for name in ("template", "reference") if hasattr(args, name)]
    if args.command == "align" and all(Path(path).is_file() for path in inputs):
        assert main(arguments) == 0, capsys.readouterr().err


@pytest.mark.parametrize("block", [b for b in BLOCKS if b.language == "bash"], ids=lambda b: b.name)
def test_bash_block(
    block: Block, workspace: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    syntax = subprocess.run(["bash", "-n"], input=block.source, text=True, capture_output=True)
    assert syntax.returncode == 0, f"{block.name}: {syntax.stderr}"
    reason = _skip_reason(block)
    if reason is not None:
        pytest.skip(f"{block.name}: {reason} (syntax checked)")
    monkeypatch.chdir(workspace)
    makefile = (ROOT / "Makefile").read_text()
    for words in commands(block.source):
        program = Path(words[0]).name
        if program == "kornia-lk":
            _check_kornia_lk(words[1:], capsys)
        elif program.startswith("python") and len(words) > 1 and words[1].endswith(".py"):
            _check_script(workspace / words[1], words[2:], monkeypatch)
        elif program == "make":
            for target in words[1:]:
                assert re.search(rf"^{re.escape(target)}:", makefile, re.M), f"{block.name}: no make target {target}"


# -- command synopses -----------------------------------------------------------------------------------------
def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {option for action in parser._actions for option in action.option_strings if option not in ("-h", "--help")}


@pytest.mark.parametrize("block", [b for b in BLOCKS if b.language == "text"], ids=lambda b: b.name)
def test_synopsis_names_every_option(block: Block) -> None:
    """A ``kornia-lk COMMAND ...`` synopsis (a text block) names exactly the options the command's parser has."""
    command = block.source.split()[1]
    if command == "train":
        pytest.skip("train's options are LightningCLI's (checked through --print_config in the bash blocks)")
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert command in action.choices, f"{block.name}: no subcommand {command!r}"
    named = set(re.findall(r"(?<![\w-])--?[A-Za-z][\w-]*", block.source)) - {"--help"}
    real = _options(action.choices[command])
    assert (sorted(real - named), sorted(named - real)) == ([], []), f"{block.name}: (missing, unknown) options"


def test_every_option_is_documented() -> None:
    """Every option of every subcommand (but train's, LightningCLI's) is named in backticks on some page."""
    pages = "\n".join(page.read_text(encoding="utf-8") for page in PAGES)
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    missing = {
        name: sorted(option for option in _options(parser) if f"`{option}" not in pages)
        for name, parser in action.choices.items()
        if name != "train"
    }
    assert {name: options for name, options in missing.items() if options} == {}


# -- the markers themselves ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_markers_are_understood(page: Path) -> None:
    assert extract(page)[1] == []


def test_extractor_reads_markers_indentation_and_languages(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "text\n\n<!-- docs-test: skip (needs a GPU) -->\n\n```python\nx = 1\n```\n\n"
        "- item\n\n    ```py\n    y = x\n    ```\n\n```text\nnot code\n```\n\n````bash\nkornia-lk --help\n````\n"
    )
    blocks, problems = extract(page)
    assert problems == []
    assert [(b.line, b.language, b.source, b.skip) for b in blocks] == [
        (5, "python", "x = 1\n", "needs a GPU"),
        (11, "python", "y = x\n", None),
        (19, "bash", "kornia-lk --help\n", None),
    ]
    page.write_text("<!-- docs-test: skip -->\n```python\nx = 1\n```\n<!-- docs-test: skip (why) -->\n\ntext\n")
    problems = extract(page)[1]
    assert len(problems) == 2 and "unknown docs-test marker" in problems[0] and "precedes no code" in problems[1]


def test_commands_join_lines_and_expand_variables() -> None:
    source = 'S="--grid 5 --only study"  # options\nrun a \\\n  b $S  # comment\n\nrun ${S} "c d"\n'
    assert commands(source) == [
        ["run", "a", "b", "--grid", "5", "--only", "study"],
        ["run", "--grid", "5", "--only", "study", "c d"],
    ]


def test_bash_checks_refuse_bad_options(
    workspace: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from kornia_lk.cli import CliError

    monkeypatch.chdir(workspace)
    with pytest.raises(CliError, match="--warp"):
        _check_kornia_lk(["align", "data/graf1.jpg", "data/graf2.jpg", "--warp", "similarity"], capsys)
    with pytest.raises(AssertionError, match="unrecognized arguments"):
        _check_kornia_lk(["train", "--config", "examples/train_vgg16.yaml", "--model.bogus", "1"], capsys)
    with pytest.raises(SystemExit):
        _check_script(workspace / "benchmarks" / "bench_memory.py", ["--no-such-option"], monkeypatch)
    _check_kornia_lk(["align", "data/graf1.jpg", "data/graf2.jpg", "--max-size", "96", "--json", "run.json"], capsys)
    assert (workspace / "run.json").is_file()  # an align line whose inputs exist runs
