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


def modules_loaded(code: str, names: list[str], timeout: float = 300) -> list[str]:
    """Which of ``names`` a fresh interpreter has imported after running ``code`` (from the project's root)."""
    import subprocess

    script = f"{code}\nimport sys\nprint(','.join(m for m in {names!r} if m in sys.modules))\n"
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    last = proc.stdout.splitlines()[-1]
    return last.split(",") if last else []


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tiers a developer picks with ``-m``: ``s3`` (the loopback S3 server), ``dask`` (a cluster),
    ``browser`` (headless Chromium) marked here by what a test uses; ``slow`` by hand, or here for a test
    of a fixture that runs a pipeline (``-m "not slow and not s3 and not dask and not browser"`` is the fast
    tier, CI runs everything)."""
    import inspect

    # module fixtures that run a pipeline or build a model for the tests that share them: seconds each
    expensive = {"flight", "moto", "versions", "models"}
    for item in items:
        if expensive & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
        function = getattr(item, "function", None)
        try:
            source = inspect.getsource(function) if function is not None else ""
        except (OSError, TypeError):
            source = ""
        if "s3" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.s3)
        if "dask" in item.name or "distributed" in source or "LocalCluster" in source or '"dask"' in source:
            item.add_marker(pytest.mark.dask)
        module = getattr(item, "module", None)
        if module is not None and module.__name__.endswith("test_report_browser"):
            item.add_marker(pytest.mark.browser)
