"""Shared test settings: hypothesis runs derandomized (seeded) so CI is repeatable, and
under CI the system tools the browser, .fis and Foxglove-schema tests need are required,
not skipped."""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=100,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci")

# The console's loops in the suite sleep between ticks rather than nap and spin (the
# product's default on two cores): a spinning loop keeps a core busy, and the suite runs
# a browser, a server and a loop at once on two cores. tests/app/test_loop_wait.py
# covers the nap (explicit options), and ``fuzzyforce bench`` times the default. A run
# may still choose: an exported FUZZYFORCE_LOOP_WAIT is kept.
os.environ.setdefault("FUZZYFORCE_LOOP_WAIT", "sleep")

#: The run's numba cache, shared by this process and the servers and loop processes the
#: tests start (they inherit the environment); kept between runs. An exported
#: NUMBA_CACHE_DIR is kept. On a fresh clone it holds none of the loop's kernels, and
#: the first-start test, which needs exactly that, runs first and compiles into it
#: (tests/app/test_startup.py first_start_cache): the suite then compiles the loop's
#: kernels once, not once there and again in a throwaway cache.
NUMBA_CACHE = Path(__file__).resolve().parent.parent / ".numba-cache"
os.environ.setdefault("NUMBA_CACHE_DIR", str(NUMBA_CACHE))

#: The test that must see a first start on a cache without the loop's kernels.
FIRST_START_TEST = (
    "tests/app/test_startup.py::test_a_first_serve_prints_the_url_says_what_it_compiles_and_runs"
)

#: What a run can require: the browser tests (Debian's chromium and Playwright), the
#: independent .fis reader (Debian's fuzzylite) and Foxglove's published JSON schemas
#: (``scripts/foxglove_schemas``, from npm) that recordings are checked against.
NEEDS = ("browser", "fuzzylite", "foxglove-schemas")


def chromium_path() -> str:
    """The chromium the browser tests launch (``FUZZYFORCE_CHROMIUM`` overrides Debian's)."""
    return os.environ.get("FUZZYFORCE_CHROMIUM", "/usr/bin/chromium")


def required() -> set[str]:
    """The needs this run must meet: all of them under ``CI=true``, else those named in
    ``FUZZYFORCE_REQUIRE`` (comma-separated); none on a developer's machine."""
    named = [n.strip() for n in os.environ.get("FUZZYFORCE_REQUIRE", "").split(",") if n.strip()]
    unknown = sorted(set(named) - set(NEEDS))
    if unknown:
        raise pytest.UsageError(
            f"FUZZYFORCE_REQUIRE: unknown {', '.join(unknown)} (known: {', '.join(NEEDS)})"
        )
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        return set(NEEDS)
    return set(named)


def missing(needs: set[str]) -> list[str]:
    """One line per required tool that is absent, each saying how to install it."""
    lines: list[str] = []
    if "browser" in needs:
        chromium = chromium_path()
        if shutil.which(chromium) is None:
            lines.append(f"chromium not found at {chromium} (apt-get install chromium)")
        if importlib.util.find_spec("playwright") is None:
            lines.append("Playwright is not importable (pip install -e '.[test]')")
    if "fuzzylite" in needs and shutil.which("fuzzylite") is None:
        lines.append("fuzzylite is not on PATH (apt-get install fuzzylite)")
    if "foxglove-schemas" in needs:
        from foxglove_check import schemas_dir

        d = schemas_dir()
        if not (d / "SceneUpdate.json").exists():
            lines.append(f"Foxglove's JSON schemas are not in {d} (bash scripts/foxglove_schemas)")
    return lines


def pytest_configure(config: pytest.Config) -> None:
    """Refuse to start when a required tool is missing, before any test is collected."""
    absent = missing(required())
    if absent:
        raise pytest.UsageError(
            "required by CI=true / FUZZYFORCE_REQUIRE but missing, so the tests that need "
            "them would skip silently:\n  " + "\n  ".join(absent)
        )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Run the first-start test before every other (see :data:`NUMBA_CACHE`)."""
    first = [item for item in items if item.nodeid == FIRST_START_TEST]
    if first:
        items[:] = first + [item for item in items if item.nodeid != FIRST_START_TEST]
