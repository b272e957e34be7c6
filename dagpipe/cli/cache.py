"""``dagpipe cache``: list, size, verify and collect an entry store; push and pull entries to and from a remote one."""

from __future__ import annotations

import argparse
import os
from typing import Any

from dagpipe.cli._common import (
    cache_options,
    debug_option,
    emit_json,
    err,
    human,
    json_option,
    parent,
    parse_age,
    parse_size,
)
from dagpipe.cli.progress import counted
from dagpipe.errors import DagpipeError, InputError


def add_commands(sub: Any) -> None:
    p = sub.add_parser(
        "cache",
        help="Inspect and clean the cache; push and pull entries to and from a remote one.",
        parents=[
            parent(
                json_option,
                debug_option,
                cache_options(
                    "a cache directory or URL (default: $DAGPIPE_CACHE or ./cache)",
                    "push, pull: the remote cache (default: $DAGPIPE_REMOTE)",
                ),
            )
        ],
    )
    p.add_argument("action", choices=["ls", "du", "gc", "verify", "push", "pull"])
    p.add_argument("--graph", action="append", metavar="GRAPH", help="push, pull: only the entries this graph needs (repeatable)")
    p.add_argument("--target", action="append", metavar="NODE", help="push, pull with --graph: only what NODE needs")
    p.add_argument("--max-age", type=parse_age, metavar="AGE", help="gc: remove entries unused for AGE (e.g. 30d)")
    p.add_argument("--max-size", type=parse_size, metavar="SIZE", help="gc: then remove least recently used until under SIZE (e.g. 20G)")
    p.add_argument("--keep", action="store_true", help="verify: report corrupt entries without discarding them")
    p.set_defaults(func=cmd_cache, opens_remote=False)  # --remote here names the other end of a push or pull


def _sync(args: argparse.Namespace) -> int:
    """``cache push`` / ``cache pull``: copy the entries a graph needs (or all) between the local and remote caches."""
    from dagpipe.cache import open_cache  # lazy, for start-up: pydantic, numpy
    from dagpipe.cache.layered import copy_entry
    from dagpipe.cache.objects import ObjectStore
    from dagpipe.execution.runner import plan
    from dagpipe.model.registry import registry

    remote_url = args.remote or os.environ.get("DAGPIPE_REMOTE")
    if not remote_url:
        raise InputError("push and pull need the remote cache: give --remote URL (or set DAGPIPE_REMOTE)", field="remote")
    registry()  # the stages' data types, to read the entries
    local = open_cache(args.cache)
    remote = ObjectStore(remote_url)
    source, target = (local.store, remote) if args.action == "push" else (remote, local.store)
    present = {e.key for e in target.entries()}  # what the target held before: a pull's plan copies as it goes
    if args.graph:
        from dagpipe.model.loader import load_graph  # lazy, for start-up: pydantic, numpy

        keys = []
        for path in args.graph:
            graph = load_graph(path)
            # pull plans through the layered cache, so an entry found remotely makes its consumers' keys known
            planning = open_cache(args.cache, remote=remote_url) if args.action == "pull" else local
            keys += [r.key for r in plan(graph, planning, targets=args.target) if r.status == "cached" and r.key]
    else:
        keys = [e.key for e in source.entries() if not e.provenance.get("corrupt")]
    copied = skipped = 0
    for key in counted(dict.fromkeys(keys), len(set(keys)), f"cache {args.action}", shown=not args.json):
        if key in present:
            skipped += 1
        elif target.lookup(key) is not None or copy_entry(source, target, key) is not None:
            copied += 1
    where = remote.url if args.action == "push" else str(local.root)
    if args.json:
        emit_json({"action": args.action, "copied": copied, "present": skipped, "to": where})
    else:
        err(f"{args.action}: {copied} entries copied to {where}, {skipped} already there")
    return 0


def cmd_cache(args: argparse.Namespace) -> int:
    from dagpipe.cache import open_store  # lazy, for start-up: numpy, xxhash

    if args.action in ("push", "pull"):
        return _sync(args)
    store = open_store(args.cache)
    where = str(getattr(store, "url", None) or getattr(store, "root", ""))
    return {"ls": _ls, "du": _du, "verify": _verify, "gc": _gc}[args.action](args, store, where)


def _ls(args: argparse.Namespace, store: Any, where: str) -> int:
    rows: list[dict[str, Any]] = [
        {
            "key": e.key,
            "stage": e.provenance.get("stage"),
            "node": e.provenance.get("node"),
            "graph": e.provenance.get("graph"),
            "bytes": e.nbytes,
            "time": e.provenance.get("time"),
            "seconds": e.provenance.get("seconds"),
            "corrupt": bool(e.provenance.get("corrupt")),
        }
        for e in store.entries()
    ]
    if args.json:
        emit_json({"cache": where, "entries": rows})
        return 0
    for r in rows:
        state = "CORRUPT" if r["corrupt"] else f"{r['stage']} ({r['node']})"
        print(f"{r['key']}  {human(r['bytes']):>10}  {r['time'] or '':<24}  {state}")
    err(f"{len(rows)} entries in {where}")
    return 0


def _du(args: argparse.Namespace, store: Any, where: str) -> int:
    per_stage: dict[str, list[int]] = {}
    for e in store.entries():
        bucket = per_stage.setdefault(str(e.provenance.get("stage", "?")), [0, 0])
        bucket[0] += 1
        bucket[1] += e.nbytes
    total = sum(b for _, b in per_stage.values())
    if args.json:
        emit_json({"cache": where, "bytes": total, "stages": {k: {"entries": v[0], "bytes": v[1]} for k, v in per_stage.items()}})
        return 0
    for name, (count, size) in sorted(per_stage.items(), key=lambda kv: -kv[1][1]):
        print(f"{name:<24} {count:>6} entries  {human(size):>10}")
    print(f"{'total':<24} {sum(c for c, _ in per_stage.values()):>6} entries  {human(total):>10}  ({where})")
    return 0


def _verify(args: argparse.Namespace, store: Any, where: str) -> int:
    checked, bad = 0, []
    entries = list(store.entries())
    for e in counted(entries, len(entries), "cache verify", shown=not args.json):
        checked += 1
        problem = store.verify(e.key)
        if problem is None:
            continue
        bad.append({"key": e.key, "node": e.provenance.get("node"), "stage": e.provenance.get("stage"), "problem": problem})
        if not args.keep:
            store.delete(e.key)
    if args.json:
        emit_json({"checked": checked, "corrupt": bad, "discarded": not args.keep})
    else:
        for b in bad:
            owner = f"node '{b['node']}' (stage '{b['stage']}')" if b.get("node") else "its node unknown (metadata unreadable)"
            print(f"{b['key']}  {owner}: {b['problem']}" + ("" if args.keep else "; discarded"))
        print(f"checked {checked} entries: {len(bad)} corrupt")
    return 1 if bad else 0


def _gc(args: argparse.Namespace, store: Any, where: str) -> int:
    if args.max_age is None and args.max_size is None:
        raise DagpipeError("cache gc needs --max-age and/or --max-size (for example --max-age 30d --max-size 20G)")

    def bar(entries: list[Any]) -> Any:
        return counted(entries, len(entries), "cache gc", shown=not args.json)

    removed, freed = store.gc(max_age_s=args.max_age, max_bytes=args.max_size, progress=bar)
    if args.json:
        emit_json({"removed": [e.key for e in removed], "bytes_freed": freed})
    else:
        print(f"removed {len(removed)} entries, freed {human(freed)}")
    return 0
