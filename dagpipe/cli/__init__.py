"""The ``dagpipe`` command: a thin layer over the library.

``main(argv) -> int`` parses arguments, calls the library and maps errors to
exit statuses in one place: 0 success, 2 invalid graph/config/override/input,
1 a failure while running. Human-readable output goes to stderr; ``--json``
puts exactly one JSON object on stdout, an error included
(``{"error": {"kind", "message", "file", "node", "field"}}``). Tracebacks
only with ``--debug``. Output piped into a reader that stops early (``head``)
ends the command quietly (status 141).

A module per command group (``run``: one graph; ``studies``: many runs;
``describe``; ``cache``), each adding its commands to the parser; the
options several commands share are declared once, in ``_common``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import traceback
from typing import Any, Sequence

import dagpipe
from dagpipe.cli import cache, describe, run, runs, studies
from dagpipe.cli._common import Parser, UsageError, emit_json, err
from dagpipe.errors import CacheError, DagpipeError, GraphError, InputError, OutputError, StageError

__all__ = ["main"]

LOG_LEVELS = ["debug", "info", "warning", "error"]


class _Version(argparse.Action):
    """``--version``: the installed distribution's version, read only when asked (the metadata's look-up costs
    every other command nothing)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: Any, values: Any, option_string: str | None = None) -> None:
        print(f"dagpipe {dagpipe.__version__}")
        parser.exit()


def _parser() -> argparse.ArgumentParser:

    parser = Parser(prog="dagpipe", description="Declarative, cached, composable graphs of typed stages.")
    parser.add_argument("--version", action=_Version, help="show the version and exit")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    level = parser.add_mutually_exclusive_group()
    level.add_argument("-v", "--verbose", action="store_true", help="log debug messages too (the same as --log-level debug)")
    level.add_argument(
        "-q", "--quiet", dest="log_quiet", action="store_true", help="log errors only, no warnings (the same as --log-level error)"
    )
    level.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        help="the least serious log messages shown on stderr (default: info); a run's record keeps its log at info and above",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (run, studies, runs, describe, cache):
        group.add_commands(sub)
    return parser


def _error_json(exc: BaseException) -> dict[str, Any]:
    """The error as ``{"kind", "message", "file", "node", "field"}`` (and every problem of a graph)."""
    where: dict[str, Any] = {"file": None, "node": None, "field": None}
    if isinstance(exc, GraphError):
        kind = "graph"
        first = exc.problems[0] if exc.problems else None
        if first is not None:
            where = {"file": first.file, "node": first.node, "field": first.field}
        where["problems"] = [{"message": p.message, "file": p.file, "node": p.node, "field": p.field} for p in exc.problems]
    elif isinstance(exc, InputError):
        kind = "input"
        where = {"file": exc.file or exc.graph, "node": exc.node, "field": exc.field, "graph": exc.graph}
    elif isinstance(exc, StageError):
        kind, where["node"], where["stage"] = "stage", exc.node, exc.stage
    elif isinstance(exc, CacheError):
        kind, where["file"] = "cache", exc.path
    elif isinstance(exc, OutputError):
        kind, where["file"] = "output", exc.path
    elif isinstance(exc, UsageError):
        kind = "usage"
    else:
        kind = "error" if isinstance(exc, DagpipeError) else "internal"
    message = str(exc) if kind != "internal" else f"{type(exc).__name__}: {exc}"
    return {"error": {"kind": kind, "message": message, **where}}


def _quiet_broken_pipe() -> int:
    """The reader of our output has gone (``dagpipe stages | head``): stop without a word, with the
    status of a process SIGPIPE ended (141), since what the command was to do is not all done.

    What is still buffered for the closed pipe goes to /dev/null, so that
    the interpreter's final flush does not complain either.
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    for stream in (sys.stdout, sys.stderr):
        try:
            os.dup2(devnull, stream.fileno())
        except (OSError, ValueError):
            pass
    return 128 + 13


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # known before parsing, so that a command line argparse refuses is answered in JSON too
    wants_json, debug = "--json" in argv, "--debug" in argv
    try:
        try:
            parser = _parser()
            args = parser.parse_args(argv)
            _check_executor_options(parser, args)
            return _dispatch(args)
        except UsageError as exc:
            if wants_json:
                emit_json(_error_json(exc))
            exc.parser.print_usage(sys.stderr)
            err(f"{exc.parser.prog}: error: {exc}")
            return 2
        except DagpipeError as exc:
            if debug:
                traceback.print_exc()
            if wants_json:
                emit_json(_error_json(exc))
            err(f"error: {exc}")
            return exc.exit_code
        except KeyboardInterrupt:
            err("interrupted")
            return 130
        except BrokenPipeError:
            raise
        except Exception as exc:  # noqa: BLE001 - a bug in dagpipe or a stage module: say so plainly
            if debug:
                traceback.print_exc()
            if wants_json:
                emit_json(_error_json(exc))
            err(f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)")
            return 1
    except BrokenPipeError:
        return _quiet_broken_pipe()


def _check_executor_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if getattr(args, "scheduler", None) and args.executor != "dask":
        raise UsageError(parser, "--scheduler needs --executor dask")
    if getattr(args, "workers", None) and args.executor == "local":
        raise UsageError(parser, "--workers needs --executor processes or dask")
    if getattr(args, "scheduler", None) and args.workers:
        raise UsageError(parser, "give --workers (a new local cluster) or --scheduler (an existing one), not both")
    if getattr(args, "scheduler", None):
        from dagpipe.execution.executors import check_scheduler_address  # lazy, for start-up: pydantic, numpy

        try:
            check_scheduler_address(args.scheduler)
        except ValueError as exc:
            raise UsageError(parser, str(exc)) from None
    tls_given = [getattr(args, f"tls_{n}", None) for n in ("ca_file", "cert", "key")]
    if any(tls_given) and not all(tls_given):
        raise UsageError(parser, "TLS needs all three of --tls-ca-file, --tls-cert and --tls-key")
    if any(tls_given) and not getattr(args, "scheduler", None):
        raise UsageError(parser, "--tls-* files are for an existing cluster's tls:// --scheduler")


def _log_level(args: argparse.Namespace) -> int:
    if getattr(args, "verbose", False):
        return logging.DEBUG
    if getattr(args, "log_quiet", False):
        return logging.ERROR
    return int(getattr(logging, (getattr(args, "log_level", None) or "info").upper()))


def _dispatch(args: argparse.Namespace) -> int:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("dagpipe: %(levelname)s: %(message)s"))
    handler.setLevel(_log_level(args))
    logger = logging.getLogger("dagpipe")
    logger.handlers[:] = [handler]
    logger.setLevel(min(handler.level, logging.INFO))  # a run's record keeps INFO and above, whatever stderr shows
    logger.propagate = False
    if getattr(args, "remote", None) and getattr(args, "opens_remote", True):
        from dagpipe.cache import open_cache  # lazy, for start-up: numpy, xxhash

        args.cache = open_cache(args.cache, remote=args.remote)  # runs and plans read through the layered cache
    code = int(args.func(args))
    sys.stdout.flush()  # here, where a reader gone away is handled, not at interpreter exit
    return code
