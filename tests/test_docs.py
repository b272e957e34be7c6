"""The documentation: the site builds with every link and reference resolved, its reference pages hold every
command and stage, the README fits on a screen, and every console block of the tutorials and how-to pages
runs as written (a doc that lies fails here)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BIN = Path(sys.executable).parent


def _user_env() -> dict[str, str]:
    """A user's shell: the project's venv on the path, none of the suite's own settings (its toy stages,
    its out root)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DAGPIPE_")}
    env.update(PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}", COLUMNS="200", NO_MKDOCS_2_WARNING="1")
    return env


def _tracked_top_level() -> list[str]:
    """The project's own top-level files and folders (what git tracks), never what runs left there (a cache,
    outputs, an MLflow store): a block's commands write into their copy, not into the project."""
    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode == 0 and listed.stdout:
        names = {line.split("/", 1)[0] for line in listed.stdout.splitlines()}
    else:  # a copy without git: every entry but the usual leftovers
        names = {p.name for p in ROOT.iterdir() if not p.name.startswith(".")} - {"cache", "out", "site", "mlruns", "mlflow.db"}
    return sorted(n for n in names if (ROOT / n).exists() and not n.startswith(".") and n not in ("cache", "out"))


@dataclass(frozen=True)
class Command:
    line: str
    expected: tuple[str, ...]  # the output shown after it ("..." stands for anything)


@dataclass(frozen=True)
class ConsoleBlock:
    page: str
    lineno: int
    commands: tuple[Command, ...]

    def __str__(self) -> str:
        return f"{self.page}:{self.lineno}"


def console_blocks(page: Path) -> list[ConsoleBlock]:
    """The ```` ```console ```` blocks of a page: ``$ `` starts a command (a line ending in ``\\`` goes on),
    the lines after it until the next command are its output as shown."""
    blocks, lines = [], page.read_text().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].strip() != "```console":
            i += 1
            continue
        start, i = i + 1, i + 1
        commands: list[tuple[str, list[str]]] = []
        while lines[i].strip() != "```":
            text = lines[i]
            if text.startswith("$ "):
                command = text[2:]
                while command.endswith("\\"):
                    i += 1
                    command = command[:-1] + " " + lines[i].strip()
                commands.append((command, []))
            elif commands:
                commands[-1][1].append(text)
            i += 1
        blocks.append(ConsoleBlock(str(page.relative_to(ROOT)), start, tuple(Command(c, tuple(o)) for c, o in commands)))
        i += 1
    return blocks


def _pages() -> list[Path]:
    return sorted(p for folder in ("tutorials", "how-to") for p in (DOCS / folder).glob("*.md"))


BLOCKS = [block for page in _pages() for block in console_blocks(page)]


_DECIMAL = r"[-+]?(?:\d+\.\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?\d+[eE][-+]?\d+"
# A decimal shown in a doc matches one printed within this relative difference: the libraries a fresh install
# resolves move results in their last digits, and a difference of two close metrics multiplies that (0.002091
# shown, 0.002089 printed). Integers, words and the order of it all match exactly.
_DECIMAL_TOLERANCE = 5e-3


def _matches(shown: str, line: str) -> bool:
    """Whether ``line`` prints what ``shown`` shows: "..." stands for anything, runs of whitespace for one
    space, and each decimal for a decimal within :data:`_DECIMAL_TOLERANCE` of it."""
    numbers: list[float] = []
    parts = []
    for part in shown.split("..."):
        pieces = re.split(f"({_DECIMAL})", part.strip())
        numbers += [float(n) for n in pieces[1::2]]
        parts.append("".join(re.escape(p) if i % 2 == 0 else f"({_DECIMAL})" for i, p in enumerate(pieces)))
    # every place the line could show it: the first whose decimals agree
    for found in re.finditer(".*?".join(parts), " ".join(line.split())):
        printed = [float(n) for n in found.groups()]
        if all(abs(a - b) <= _DECIMAL_TOLERANCE * max(abs(a), abs(b)) for a, b in zip(numbers, printed)):
            return True
    return False


def _check_output(command: Command, output: str) -> None:
    """Every line shown appears in the output, in order (whitespace runs compared as one space)."""
    lines = output.splitlines()
    at = 0
    for shown in (s for s in command.expected if s.strip() and s.strip() != "..."):
        while at < len(lines) and not _matches(" ".join(shown.split()), lines[at]):
            at += 1
        assert at < len(lines), f"$ {command.line}\nshown but not printed: {shown!r}\nprinted:\n{output[-4000:]}"
        at += 1


def test_a_shown_line_matches_what_is_printed_and_nothing_else() -> None:
    shown = "avg_gt_mask_mae_mm 15.69 -> 15.96 +0.274 (+1.7 %) ... 23 stages"
    assert _matches(shown, "  avg_gt_mask_mae_mm   15.69 -> 15.96   +0.2741 (+1.7 %) in 23 stages")
    assert _matches("median -0.002091 (-2.8 %)", "median -0.002089 (-2.8 %)")
    assert not _matches(shown, "avg_gt_mask_mae_mm 15.69 -> 15.96 +0.29 (+1.7 %) in 23 stages")  # a decimal moved
    assert not _matches(shown, "avg_gt_mask_mae_mm 15.69 -> 15.96 +0.274 (+1.7 %) in 24 stages")  # an integer
    assert not _matches(shown, "avg_gt_mask_mae_mm 15.69 -> 15.96 -0.274 (+1.7 %) in 23 stages")  # a sign
    assert not _matches("v5 -> v6", "v5 -> v7") and not _matches("1.5e-3 px", "1.6e-3 px")
    assert _matches("frame 1/4 t000: ok", "frame 1/4 t000: ok (23/92 stages)")
    assert _matches("x 0.5 s", "x 0.9 s, x 0.5 s") and _matches("... 0.5 s", "took 0.5 s, then 0.9 s")


@pytest.mark.slow
@pytest.mark.parametrize("block", BLOCKS, ids=str)
def test_a_console_block_runs_as_written(block: ConsoleBlock, tmp_path: Path) -> None:
    """Its commands run in order in a copy of the project's root (its files linked) with a fresh ``cache/``
    and ``out/`` of their own, each exiting 0, or non-zero where it shows an error, and printing what the
    block shows."""
    project = tmp_path / "project"
    project.mkdir()
    for name in _tracked_top_level():
        (project / name).symlink_to(ROOT / name)
    env = _user_env()
    for command in block.commands:
        proc = subprocess.run(
            ["bash", "-c", command.line], cwd=project, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=900
        )
        output = proc.stdout
        fails = any(line.startswith("error:") for line in command.expected)
        assert (proc.returncode != 0) == fails, f"{block}: $ {command.line}\nexit {proc.returncode}\n{output[-4000:]}"
        _check_output(command, output)


def test_the_tutorials_have_console_blocks() -> None:
    """A tutorial shows what to type and what comes back, so that this file checks it."""
    bare = [p.name for p in sorted((DOCS / "tutorials").glob("*.md")) if not console_blocks(p)]
    assert bare == []


@pytest.mark.slow
def test_the_site_builds_strictly_with_every_command_and_stage(tmp_path: Path) -> None:
    """``mkdocs build --strict``: a broken link, a missing anchor or reference, or a page out of the nav fails.
    The generated reference holds every command and every registered stage."""
    proc = subprocess.run(
        [str(BIN / "mkdocs"), "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=_user_env(),
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    from dagpipe.cli import _parser
    from dagpipe.model.registry import registry

    commands = (tmp_path / "site" / "reference" / "commands" / "index.html").read_text()
    stages = (tmp_path / "site" / "reference" / "stages" / "index.html").read_text()
    subcommands = next(a for a in _parser()._actions if a.dest == "command").choices
    assert [c for c in subcommands if f"dagpipe {c}</code>" not in commands] == []
    builtin = [name for name, stage in registry().items() if stage.module.split(".")[0] == "stages"]  # not the suite's toys
    assert builtin and [s for s in builtin if f"<code>{s}</code>" not in stages] == []


def test_the_readme_fits_on_a_screen_and_its_links_resolve() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme)
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert links and missing == []
