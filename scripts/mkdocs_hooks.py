"""mkdocs hooks: the reference pages generated from the code when the site is built (never hand-copied),
and the changelog, which lives at the project's root, included as a page."""

from __future__ import annotations

from pathlib import Path

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]


def on_files(files: Files, config: MkDocsConfig) -> Files:
    from dagpipe.cli import _parser
    from dagpipe.cli.reference import commands_markdown
    from dagpipe.presentation.describe import stages_markdown

    pages = {
        "reference/commands.md": commands_markdown(_parser()),
        "reference/stages.md": stages_markdown(),
        "changelog.md": (ROOT / "CHANGELOG.md").read_text(),
    }
    for uri, content in pages.items():
        files.append(File.generated(config, uri, content=content))
    return files
