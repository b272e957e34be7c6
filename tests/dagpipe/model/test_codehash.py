from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

BASE = '''
import numba
import numpy as np
from dagpipe import Config, stage
from tests.toy_stages import Numbers


@numba.njit
def kernel(x):
    return x + 1


def helper(x):
    return kernel(x) * 2


class C(Config):
    k: int = 1


@stage("fp_probe", outputs={"numbers": Numbers})
def probe(config: C, numbers: Numbers) -> Numbers:
    """Docstring."""
    return Numbers(helper(numbers.values) + config.k)
'''

VARIANTS = {
    "base": BASE,
    "comment": BASE.replace("return kernel(x) * 2", "return kernel(x) * 2  # doubled, see notes").replace(
        '"""Docstring."""', '"""Other words."""\n    # a comment'
    ),
    "formatting": BASE.replace("helper(numbers.values) + config.k", "helper( numbers.values )+config.k"),
    "body": BASE.replace("+ config.k", "- config.k"),
    "helper_body": BASE.replace("return kernel(x) * 2", "return kernel(x) * 3"),
    "jit_kernel_body": BASE.replace("return x + 1", "return x + 2"),
}


def _stage_code(path: Path, module: str, stage_name: str, *probes: str) -> list[str]:
    """In a fresh interpreter: import ``module`` from ``path``, print the stage's code fingerprint and ``probes``."""
    code = (
        f"import sys; sys.path.insert(0, {str(path)!r})\n"
        f"import {module}\n"
        "from dagpipe.model.primitives import registered_stages\n"
        "from dagpipe.model.keys import stage_code\n"
        f"print(stage_code(registered_stages()[{stage_name!r}]))\n" + "".join(f"print({probe})\n" for probe in probes)
    )
    root = Path(__file__).resolve().parents[3]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, check=True)
    return out.stdout.split()


def _fingerprint(tmp: Path, source: str) -> str:
    (tmp / "fp_module.py").write_text(textwrap.dedent(source))
    return _stage_code(tmp, "fp_module", "fp_probe")[0]


def test_a_remembered_fingerprint_is_of_its_own_checkouts_code(tmp_path):
    """Two checkouts (one module name, other code) sharing a cache's memo: each gets its own code's fingerprint,
    never the other's remembered one."""
    memo = tmp_path / "memo"
    prints = []
    for name, source in (("a", VARIANTS["base"]), ("b", VARIANTS["body"])):
        checkout = tmp_path / name
        checkout.mkdir()
        (checkout / "fp_module.py").write_text(textwrap.dedent(source))
        code = (
            f"import sys; sys.path.insert(0, {str(checkout)!r})\n"
            "import fp_module\n"
            "from dagpipe.model.codehash import CodeMemo\n"
            f"memo = CodeMemo(__import__('pathlib').Path({str(memo)!r}))\n"
            "print(memo.fingerprint(fp_module.probe)); memo.flush()\n"
        )
        done = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[3], check=True
        )
        prints.append(done.stdout.strip())
    assert prints[0] != prints[1] and len(list(memo.iterdir())) == 2


class TestCodeFingerprint:
    @pytest.mark.slow
    def test_comments_and_formatting_do_not_count_code_does(self, tmp_path):
        prints = {name: _fingerprint(tmp_path, source) for name, source in VARIANTS.items()}
        assert prints["comment"] == prints["base"]
        assert prints["formatting"] == prints["base"]
        assert prints["body"] != prints["base"]
        # project code the stage calls is part of its fingerprint
        assert prints["helper_body"] != prints["base"]
        # including compiled kernels (numba dispatchers are followed to their Python function)
        assert prints["jit_kernel_body"] != prints["base"]


LAZY_STAGE = """
from dagpipe import Config, stage
from tests.toy_stages import Numbers


class C(Config):
    pass


@stage("fp_lazy_probe", outputs={"numbers": Numbers})
def probe(config: C, numbers: Numbers) -> Numbers:
    from . import _maths as maths
    from ._more import offset

    return Numbers(maths.double(numbers.values) + offset())
"""

LAZY_MODULES = {
    "_maths.py": "from ._deep import scale\n\n\ndef double(x):\n    return x * scale()\n",
    "_more.py": "def offset():\n    return 1\n",
    "_deep.py": "def scale():\n    return 2\n",
}


def _lazy_fingerprint(tmp: Path, changes: dict[str, str]) -> tuple[str, bool]:
    package = tmp / "fp_pkg"
    package.mkdir(parents=True, exist_ok=True)
    (package / "__init__.py").write_text("")
    (package / "stage_mod.py").write_text(LAZY_STAGE)
    for name, text in {**LAZY_MODULES, **changes}.items():
        (package / name).write_text(text)
    fingerprint, imported = _stage_code(
        tmp, "fp_pkg.stage_mod", "fp_lazy_probe", "any(m in sys.modules for m in ('fp_pkg._maths', 'fp_pkg._more', 'fp_pkg._deep'))"
    )
    return fingerprint, imported == "True"


class TestLazyImports:
    @pytest.mark.slow
    def test_modules_imported_inside_a_stage_count_without_being_imported(self, tmp_path):
        base, imported = _lazy_fingerprint(tmp_path / "a", {})
        assert not imported, "fingerprinting must not import the stage's lazy modules"
        comment = _lazy_fingerprint(tmp_path / "b", {"_more.py": "def offset():\n    # one\n    return 1\n"})[0]
        assert comment == base
        for name, text in {
            "_more.py": "def offset():\n    return 2\n",
            "_maths.py": LAZY_MODULES["_maths.py"].replace("x * scale()", "x * scale() + 0"),
            "_deep.py": "def scale():\n    return 3\n",  # imported by a lazily imported module
        }.items():
            assert _lazy_fingerprint(tmp_path / name.strip("_.py"), {name: text})[0] != base, name


CONSTANT_STAGE = """
from dagpipe import Config, stage
from tests.toy_stages import Numbers

from . import _tables
from ._tables import OFFSETS

STEP = 2
SCALES = (STEP, STEP * 3)


class C(Config):
    pass


@stage("fp_constant_probe", outputs={"numbers": Numbers})
def probe(config: C, numbers: Numbers) -> Numbers:
    return Numbers(numbers.values * SCALES[0] + OFFSETS[0] + _tables.BIAS)
"""

CONSTANT_TABLES = "BASE = 1\nOFFSETS = [BASE, 2]\nBIAS = 0.5\nUNUSED = 7\n"


def _constant_fingerprint(tmp: Path, stage: str = CONSTANT_STAGE, tables: str = CONSTANT_TABLES) -> str:
    package = tmp / "fp_const"
    package.mkdir(parents=True, exist_ok=True)
    (package / "__init__.py").write_text("")
    (package / "stage_mod.py").write_text(stage)
    (package / "_tables.py").write_text(tables)
    return _stage_code(tmp, "fp_const.stage_mod", "fp_constant_probe")[0]


class TestConstants:
    @pytest.mark.slow
    def test_a_changed_constant_moves_the_key_an_unused_one_does_not(self, tmp_path):
        """A stage's result depends on the module constants it reads as much as on its code: the statements
        that define them count, where they are bound (this module, a module the name was imported from, a
        module named by attribute) and the constants those statements read in turn."""
        base = _constant_fingerprint(tmp_path / "base")
        assert _constant_fingerprint(tmp_path / "comment", tables=CONSTANT_TABLES.replace("BIAS = 0.5", "BIAS = 0.5  # half")) == base
        assert _constant_fingerprint(tmp_path / "unused", tables=CONSTANT_TABLES.replace("UNUSED = 7", "UNUSED = 8")) == base
        changed = {
            "own constant read through another": dict(stage=CONSTANT_STAGE.replace("STEP = 2", "STEP = 3")),
            "own constant": dict(stage=CONSTANT_STAGE.replace("SCALES = (STEP, STEP * 3)", "SCALES = (STEP * 2, STEP * 3)")),
            "imported by name": dict(tables=CONSTANT_TABLES.replace("OFFSETS = [BASE, 2]", "OFFSETS = [BASE, 3]")),
            "read by the imported one": dict(tables=CONSTANT_TABLES.replace("BASE = 1", "BASE = 4")),
            "by attribute": dict(tables=CONSTANT_TABLES.replace("BIAS = 0.5", "BIAS = 0.25")),
        }
        for what, change in changed.items():
            assert _constant_fingerprint(tmp_path / what.replace(" ", "_"), **change) != base, what

    @pytest.mark.slow
    def test_constants_however_bound(self, tmp_path):
        """A star import, an import inside try, a table changed after its assignment, an object a call made
        (a configured decorator) and a long chain of constants are all followed; a module run with
        ``python -m`` resolves its relative imports."""
        stage = CONSTANT_STAGE.replace(
            "from ._tables import OFFSETS\n",
            "from ._tables import OFFSETS\nfrom ._star import *\ntry:\n    from ._more import EXTRA\nexcept ImportError:\n    EXTRA = 0\n"
            "import functools\n_memo = functools.lru_cache(maxsize=8)\nTABLE = {'a': 1}\nTABLE.update(a=2)\n"
            + "".join(f"C{i} = C{i - 1} + 1\n" if i else "C0 = 1\n" for i in range(600)),
        ).replace(
            "return Numbers(numbers.values * SCALES[0] + OFFSETS[0] + _tables.BIAS)",
            "return Numbers(numbers.values * SCALES[0] + OFFSETS[0] + _tables.BIAS + STAR + EXTRA + TABLE['a'] + C599 + _memo(len)(''))",
        )
        extra = {"_star.py": "STAR = 1\n", "_more.py": "EXTRA = 1\n"}

        def fingerprint(name: str, stage_text: str = stage, **changes: str) -> str:
            package = tmp_path / name / "fp_const"
            package.mkdir(parents=True)
            for file, text in {**extra, **changes}.items():
                (package / file).write_text(text)
            return _constant_fingerprint(tmp_path / name, stage=stage_text)

        base = fingerprint("base")
        for what, (stage_text, changes) in {
            "star": (stage, {"_star.py": "STAR = 2\n"}),
            "try": (stage, {"_more.py": "EXTRA = 2\n"}),
            "mutation": (stage.replace("TABLE.update(a=2)", "TABLE.update(a=3)"), {}),
            "decorator object": (stage.replace("maxsize=8", "maxsize=9"), {}),
            "chain": (stage.replace("C0 = 1\n", "C0 = 2\n"), {}),
        }.items():
            assert fingerprint(what.replace(" ", "_"), stage_text, **changes) != base, what
        # run as a script of its package: relative imports resolve from its spec
        root = Path(__file__).resolve().parents[3]
        main = tmp_path / "base" / "fp_const" / "stage_mod.py"
        main.write_text(
            main.read_text()
            + "\nif __name__ == '__main__':\n    from dagpipe.model.codehash import code_fingerprint\n    print(code_fingerprint(probe.__wrapped__ if hasattr(probe, '__wrapped__') else probe))\n"
        )
        env = {**os.environ, "PYTHONPATH": f"{tmp_path / 'base'}{os.pathsep}{root}"}
        out = subprocess.run([sys.executable, "-m", "fp_const.stage_mod"], capture_output=True, text=True, cwd=root, env=env)
        assert out.returncode == 0, out.stderr
