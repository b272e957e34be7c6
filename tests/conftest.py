from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("DAGPIPE_PLUGINS", "tests.toy_stages")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# runs without --out (in this process and in the CLI subprocesses the tests start)
# write outside the checkout
os.environ["DAGPIPE_OUT"] = tempfile.mkdtemp(prefix="dagpipe-test-out-")
atexit.register(shutil.rmtree, os.environ["DAGPIPE_OUT"], True)
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture
def cache_dir(tmp_path: Path) -> Path:
    return tmp_path / "cache"


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path
