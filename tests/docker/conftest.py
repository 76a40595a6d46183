"""Fixtures of the container tests: a private Docker engine, the image built on a local base.

The tests are marked ``docker`` (``-m 'not docker'`` skips them). They skip only when this
host truly cannot run the engine (not Linux, not root, nothing to install it with); any
other failure, a package that does not install or a build that breaks, fails them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import engine as docker_engine

IMAGE = "etcs-hil:test"
_FIGURES = pytest.StashKey[dict[str, Any]]()


def _revision() -> str:
    probe = subprocess.run(["git", "-C", str(docker_engine.ROOT), "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=30, check=False)  # fmt: skip
    return probe.stdout.strip() if probe.returncode == 0 else "unknown"


@pytest.fixture(scope="session")
def figures(pytestconfig: pytest.Config) -> dict[str, Any]:
    return pytestconfig.stash.setdefault(_FIGURES, {})


@pytest.fixture(scope="session")
def engine(figures: dict[str, Any]) -> Iterator[docker_engine.Engine]:
    can_run, reason = docker_engine.host_can_run_docker()
    if not can_run:
        pytest.skip(f"the Docker engine cannot run on this host: {reason}")
    firewall_before = docker_engine.firewall_state()
    assets = docker_engine.prepare()
    figures.update({f"{step}_s": s for step, s in assets.seconds.items()})
    eng = docker_engine.Engine(assets)
    try:
        eng.start()
        figures["daemon_start_s"] = eng.start_s
        figures["base_import_s"] = eng.load_base()
        yield eng
    finally:
        eng.close()
    firewall_after = docker_engine.firewall_state()
    assert firewall_after == firewall_before, "the Docker tests changed the host's firewall or forwarding"


@pytest.fixture(scope="session")
def image(engine: docker_engine.Engine, tmp_path_factory: pytest.TempPathFactory, figures: dict[str, Any]) -> str:
    """The project's docker/Dockerfile built on the local Debian base, offline, from a wheelhouse."""
    started = time.monotonic()
    context = docker_engine.build_context(tmp_path_factory.mktemp("docker-context"))
    figures["wheelhouse_s"] = time.monotonic() - started
    started = time.monotonic()
    engine.docker(
        "build", "--quiet", "-f", str(context / "docker" / "Dockerfile"), "-t", IMAGE,
        "--build-arg", f"BASE_IMAGE={docker_engine.BASE_IMAGE}",
        "--build-arg", "PIP_OPTIONS=--no-index --find-links /src/docker/wheelhouse",
        "--build-arg", f"VERSION={docker_engine.project_version()}",
        "--build-arg", f"REVISION={_revision()}",
        "--build-arg", f"SOURCE=file://{docker_engine.ROOT}",
        str(context), timeout_s=1200,
    )  # fmt: skip
    figures["image_build_s"] = time.monotonic() - started
    return IMAGE


@pytest.fixture
def rig_out(tmp_path: Path) -> Path:
    """A folder the containers' user (uid 10001) can write, mounted as the rig's out/."""
    out = tmp_path / "rig"
    out.mkdir()
    os.chmod(out, 0o777)  # noqa: PTH101 - chmod with a mode literal reads clearer here
    return out


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    """After a run that used the engine: what each step cost, and the image's size."""
    del exitstatus
    figures = config.stash.get(_FIGURES, None)
    if not figures:
        return
    terminalreporter.section("Docker figures (tests/docker)")
    terminalreporter.line(", ".join(f"{key} {value:.1f}" if isinstance(value, float) else f"{key} {value}"
                                    for key, value in sorted(figures.items())))  # fmt: skip
