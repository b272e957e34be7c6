"""Cache keys: a pure function of what determines a stage's output.

key = xxh3-128 of the canonical JSON of the stage name, its code fingerprint
(plus its ``version`` salt), its validated config (file fields replaced by
their content digests) and the content digests of its inputs. Because
inputs enter by content digest, an upstream stage that re-runs and produces
bit-identical output leaves every downstream key unchanged (early cutoff).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from dagpipe.errors import InputError
from dagpipe.model.codehash import CodeMemo, code_fingerprint
from dagpipe.model.hashing import FileDigests, digest_json
from dagpipe.model.primitives import Config, Stage, file_fields

__all__ = ["KeyParts", "cache_key", "key_parts"]

KEY_FORMAT = 2  # 2: entries are in store format 2 (packed arrays); old entries are simply misses


@dataclass(frozen=True)
class KeyParts:
    """Everything a key is made of, kept so ``plan`` can say what changed."""

    stage: str
    code: str
    config: Mapping[str, Any]
    inputs: Mapping[str, str]
    files: Mapping[str, str]

    @property
    def key(self) -> str:
        return cache_key(self)

    def as_record(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "stage": self.stage,
            "code": self.code,
            "config": dict(self.config),
            "inputs": dict(self.inputs),
            "files": dict(self.files),
        }


def cache_key(parts: KeyParts) -> str:
    return digest_json(
        {
            "format": KEY_FORMAT,
            "stage": parts.stage,
            "code": parts.code,
            "config": parts.config,
            "inputs": parts.inputs,
            "files": parts.files,
        }
    )


def stage_code(stage: Stage, memo: CodeMemo | None = None) -> str:
    fingerprint = memo.fingerprint(stage.fn, stage.config) if memo else code_fingerprint(stage.fn, stage.config)
    return fingerprint if stage.version is None else f"{fingerprint}+{stage.version}"


def key_parts(stage: Stage, config: Config, inputs: Mapping[str, str], files: FileDigests, code_memo: CodeMemo | None = None) -> KeyParts:
    """The key parts of running ``stage`` with ``config`` on inputs with these digests.

    Raises :class:`InputError` (with the field) when a file field names a
    file that cannot be read (the runner checks existence before it starts).
    """
    config_json = config.model_dump(mode="json")
    file_digests: dict[str, str] = {}
    for name in file_fields(type(config)):
        value = config_json.get(name)
        if value in (None, ""):
            continue
        path = Path(value)
        try:
            file_digests[name] = files.digest(path)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", field=name, file=str(path)) from None
        config_json[name] = f"<content {file_digests[name]}>"
    return KeyParts(stage.name, stage_code(stage, code_memo), config_json, dict(inputs), file_digests)
