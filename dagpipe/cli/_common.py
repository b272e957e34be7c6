"""What the command groups share: a parser that raises instead of exiting, parent parsers for the
options several commands take (declared once here), printing, and loading a graph from the
command line's arguments."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, NoReturn

from dagpipe.errors import InputError
from dagpipe.fileio import write_atomic

REMOTE_HELP = "a remote cache behind --cache (s3://...): reads fall through to it, writes go to both (default: $DAGPIPE_REMOTE)"


class UsageError(Exception):
    """A command line argparse refuses; ``main`` reports it (exit 2), as JSON too under ``--json``."""

    def __init__(self, parser: argparse.ArgumentParser, message: str) -> None:
        super().__init__(message)
        self.parser = parser


class Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)  # --js is not --json: an option is spelled out
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:  # argparse would print and exit here
        raise UsageError(self, message)


def parent(*declare: Callable[[argparse.ArgumentParser], Any]) -> argparse.ArgumentParser:
    """A parent parser (``parents=[...]`` of a command) holding the options ``declare`` add."""
    parser = Parser(add_help=False)
    for add in declare:
        add(parser)
    return parser


def json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def debug_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")


def quiet_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")


def skip_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--skip", action="append", metavar="NODE", help="leave NODE and what needs it out of the run, e.g. figures (repeatable)")


def executor_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--executor",
        choices=["local", "processes", "dask"],
        default="local",
        help="where cache misses run: in this process, a process pool, or Dask distributed (default: local)",
    )
    p.add_argument("--workers", type=positive, metavar="N", help="processes/dask: number of worker processes (dask: a LocalCluster)")
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help="dask: an existing cluster's scheduler (tls://host:8786; tcp:// only on a trusted network)"
    )
    p.add_argument("--tls-ca-file", metavar="PEM", help="dask, tls:// scheduler: the certificate authority's certificate")
    p.add_argument("--tls-cert", metavar="PEM", help="dask, tls:// scheduler: this client's certificate")
    p.add_argument("--tls-key", metavar="PEM", help="dask, tls:// scheduler: this client's private key")


def tls_files(args: argparse.Namespace) -> Any:
    """The TLS files of an existing cluster's ``tls://`` scheduler, when the command line names them."""
    from dagpipe.execution.executors import TLSFiles  # lazy, for start-up: pydantic, numpy

    return TLSFiles(args.tls_ca_file, args.tls_cert, args.tls_key) if args.tls_ca_file or args.tls_cert or args.tls_key else None


def cache_options(
    cache_help: str | None = "cache root (default: $DAGPIPE_CACHE or ./cache)", remote_help: str | None = REMOTE_HELP
) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cache", metavar="DIR", help=cache_help)
        if remote_help is not None:
            p.add_argument("--remote", metavar="URL", help=remote_help)

    return add


def override_options(where: str = "") -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--set", action="append", metavar="NODE.FIELD=VALUE", help=f"override a config field{where} (repeatable)")
        p.add_argument(
            "--stage",
            action="append",
            metavar="NODE=STAGE",
            help=f"give a node another stage{where}, its config afresh (repeatable; the same as --set NODE.stage=STAGE)",
        )

    return add


def emit_json(value: Any) -> None:
    sys.stdout.write(json.dumps(value, indent=1, allow_nan=True) + "\n")


def err(text: str = "") -> None:
    sys.stderr.write(text + "\n")


def out_root() -> Path:
    """Where outputs go without --out: ``$DAGPIPE_OUT`` or ``./out``."""
    return Path(os.environ.get("DAGPIPE_OUT") or "out")


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    from dagpipe.model.edits import parse_overrides  # lazy, for start-up: pydantic, numpy

    return parse_overrides(args.set or [], args.stage or [])


def load(args: argparse.Namespace) -> Any:
    from dagpipe.model.loader import load_graph  # lazy, for start-up: pydantic, numpy

    return load_graph(args.graph, overrides(args)).without(getattr(args, "skip", None) or [])


def hook_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--hook",
        action="append",
        metavar="NAME",
        help="a hook an installed package registers (entry points 'dagpipe.hooks', e.g. mlflow), told of the run's "
        "events (repeatable; default: $DAGPIPE_HOOKS, comma-separated)",
    )


def plugin_hooks(args: argparse.Namespace) -> list[Any]:
    """The plugin hooks ``--hook`` (else ``$DAGPIPE_HOOKS``) names, made."""
    from dagpipe.execution.hooks import load_hooks  # lazy, for start-up: pydantic, numpy

    names = getattr(args, "hook", None) or os.environ.get("DAGPIPE_HOOKS", "").split(",")
    return load_hooks(names)


def strict(args: argparse.Namespace, warnings: int) -> int:
    """With --strict, a run whose stages warned exits 2 (its outputs are written all the same)."""
    if args.strict and warnings:
        err(f"error: --strict: the stages warned {warnings} time{'s' * (warnings != 1)} (see above); fix the inputs or drop --strict")
        return 2
    return 0


def write_output(path: Path, data: bytes | str, option: str) -> Path:
    """A file named on the command line, written atomically (a link there is replaced, not written through)."""
    try:
        return write_atomic(path, data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as exc:
        raise InputError(f"cannot write it ({exc.strerror or exc})", field=option, file=str(path)) from None


_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgt]?)i?b?\s*$", re.I)
_AGE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhdw]?)\s*$", re.I)


def positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return value


def parse_size(text: str) -> int:
    match = _SIZE.match(text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected a size such as 500M or 10G, got {text!r}")
    return int(float(match.group(1)) * 1024 ** "bkmgt".index((match.group(2) or "b").lower()))


def parse_age(text: str) -> float:
    match = _AGE.match(text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected an age such as 12h or 7d, got {text!r}")
    unit = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}[(match.group(2) or "s").lower()]
    return float(match.group(1)) * unit


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"
