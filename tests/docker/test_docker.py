"""The rig in containers, on the real Docker engine: the image, the compose profiles, health and stop.

Every wait is bounded, and exit codes are read from the containers (``docker inspect``) and
from the written reports, not only from compose: ``docker compose up --exit-code-from``
with engine 20.10 has returned 0 for a service that exited 3.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from engine import ROOT, Engine, project_version

pytestmark = pytest.mark.docker

COMPOSE_FILE = ROOT / "docker" / "compose.yaml"
#: An image this size or larger is a regression worth a look (measured: about 640 MB on a 170 MB Debian base).
MAX_IMAGE_MB = 900
#: The longest a whole compose run of a 1 s scenario may take on a loaded machine (measured: 8-9 s idle).
RIG_TIMEOUT_S = 300.0


def _compose_env(image: str, out: Path, **settings: str) -> dict[str, str]:
    return {"ETCS_IMAGE": image, "ETCS_OUT": str(out), **settings}


@pytest.fixture
def project(engine: Engine) -> Iterator[str]:
    """A compose project name of this test's own; its containers and network are removed afterwards."""
    name = f"etcs-test-{uuid.uuid4().hex[:8]}"
    yield name
    engine.docker("compose", "-f", str(COMPOSE_FILE), "-p", name, "--profile", "test", "--profile", "multicast",
                  "down", "--volumes", "--remove-orphans", "--timeout", "5", timeout_s=120, check=False)  # fmt: skip


def _compose(engine: Engine, project: str, env: dict[str, str], *args: str,
             timeout_s: float = RIG_TIMEOUT_S, check: bool = False) -> subprocess.CompletedProcess[str]:  # fmt: skip
    return engine.docker("compose", "-f", str(COMPOSE_FILE), "-p", project, *args, env=env, timeout_s=timeout_s,
                         check=check)  # fmt: skip


def _state(engine: Engine, container: str) -> dict[str, Any]:
    out = engine.docker("inspect", "--format", "{{json .State}}", container, timeout_s=30).stdout
    return dict(json.loads(out))


def _wait_for(what: str, probe: Any, timeout_s: float, interval_s: float = 0.5) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


def _health(engine: Engine, container: str) -> str:
    return str(_state(engine, container).get("Health", {}).get("Status", "none"))


# --- the image ------------------------------------------------------------------------------------


def test_the_image_runs_as_a_non_root_user_with_the_commands_on_path(
    engine: Engine, image: str, figures: dict[str, Any]
) -> None:
    version = project_version()
    out = engine.docker(
        "run", "--rm", "--network", "none", image, "sh", "-c",
        "id -u; etcs-hil --version; etcs-emulator --version; etcs-controller --version",
        timeout_s=120,
    ).stdout.split("\n")  # fmt: skip
    assert out[0] == "10001"
    assert out[1:4] == [f"etcs-hil {version}", f"etcs-emulator {version}", f"etcs-controller {version}"]

    config = json.loads(engine.docker("inspect", "--format", "{{json .Config}}", image, timeout_s=30).stdout)
    assert config["User"] == "etcs"
    labels = config["Labels"]
    assert labels["org.opencontainers.image.version"] == version
    assert re.fullmatch(r"[0-9a-f]{40}|unknown", labels["org.opencontainers.image.revision"])
    assert labels["org.opencontainers.image.source"] == f"file://{ROOT}"
    assert config["Healthcheck"]["Test"][:4] == ["CMD", "python3", "-m", "etcs_common.heartbeat"]
    # The Dockerfile's own default version (what a user's plain `docker build` labels) is pyproject's.
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text(encoding="utf-8")
    assert f"ARG VERSION={version}\n" in dockerfile

    size_mb = int(engine.docker("image", "inspect", "--format", "{{.Size}}", image, timeout_s=30).stdout) / 1e6
    figures["image_mb"] = round(size_mb)
    assert size_mb < MAX_IMAGE_MB, f"the image is {size_mb:.0f} MB"


# --- the test profile: the rig in three containers, the verdict in a fourth ------------------------


@pytest.mark.parametrize(
    ("scenario", "law", "verdict"),
    [("scenarios/case1.yaml", "ablf", "pass"), ("scenarios/faults/plate_stuck.yaml", "pid", "fail")],
    ids=["case1-ablf-pass", "plate_stuck-pid-fail"],
)
def test_the_test_profile_runs_the_rig_and_exits_with_the_verdict_of_the_recorded_log(
    engine: Engine, image: str, project: str, rig_out: Path, figures: dict[str, Any],
    scenario: str, law: str, verdict: str,
) -> None:  # fmt: skip
    env = _compose_env(image, rig_out, ETCS_SCENARIO=scenario, ETCS_LAW=law)
    started = time.monotonic()
    run = _compose(engine, project, env, "--profile", "test", "run", "--rm", "verdict")
    figures[f"compose_test_{verdict}_s"] = time.monotonic() - started
    assert run.returncode == (0 if verdict == "pass" else 1), run.stdout[-2000:] + run.stderr[-2000:]

    # The nodes' own exit codes, from the engine: the emulator judges its run too.
    codes = {service: _state(engine, f"{project}-{service}-1")["ExitCode"]
             for service in ("recorder", "controller", "emulator")}  # fmt: skip
    assert codes == {"recorder": 0, "controller": 0, "emulator": 0 if verdict == "pass" else 1}

    report = json.loads((rig_out / "report" / "report.json").read_text())
    assert report["verdict"] == verdict
    emulator = json.loads((rig_out / "emulator" / "report.json").read_text())
    assert emulator["verdict"] == verdict and emulator["completed"] is True
    controller = json.loads((rig_out / "controller.json").read_text())
    # Lock-step: one command per status, every one of them seen by the recorder in the third container.
    assert controller["commands"] == controller["statuses"] > 900
    assert report["receive"]["rejected"] == {} and report["malformed_lines"] == 0
    assert report["receive"]["accepted"]["ETC_Command"] == controller["commands"]
    junit = (rig_out / "report" / "junit.xml").read_text()
    assert ("<failure" in junit) == (verdict == "fail")
    if verdict == "fail":
        assert any("angle bound" in reason for reason in report["reasons"])
    # The recorder's view and the emulator's agree on the metrics (the same run, seen from outside).
    # The log holds the angle quantised to the DBC's LSB, which can move the settling instant
    # across one sample: two periods of tolerance; the error to within a few LSB.
    assert report["metrics"]["settling_time_s"] == pytest.approx(emulator["metrics"]["settling_time_s"], abs=2.5e-3)
    assert report["metrics"]["max_abs_error_rad"] == pytest.approx(emulator["metrics"]["max_abs_error_rad"], abs=1e-3)


# --- health and stop --------------------------------------------------------------------------------


def test_the_health_check_follows_the_loop_and_sigterm_stops_the_node_with_143_and_its_report(
    engine: Engine, image: str, rig_out: Path, figures: dict[str, Any]
) -> None:
    name = f"etcs-health-{uuid.uuid4().hex[:8]}"
    engine.docker(
        "run", "-d", "--name", name, "--health-interval", "1s", "--health-retries", "2",
        "-v", f"{rig_out}:/rig/out", image,
        "etcs-controller", "scenarios/case1.yaml", "--report", "out/controller.json",
        "-i", "udp_multicast", "--idle-timeout", "0", timeout_s=60,
    )  # fmt: skip
    try:
        _wait_for("the waiting controller to turn healthy", lambda: _health(engine, name) == "healthy", 60)
        pid = int(_state(engine, name)["Pid"])
        os.kill(pid, signal.SIGSTOP)  # the loop stops; the health check's own process still runs
        stopped = time.monotonic()
        try:
            _wait_for("the stopped loop to turn unhealthy", lambda: _health(engine, name) == "unhealthy", 60)
            figures["unhealthy_after_stop_s"] = time.monotonic() - stopped
        finally:
            os.kill(pid, signal.SIGCONT)
        _wait_for("the resumed loop to turn healthy again", lambda: _health(engine, name) == "healthy", 60)

        engine.docker("stop", "--time", "20", name, timeout_s=60)  # SIGTERM, then SIGKILL after 20 s
        state = _state(engine, name)
        assert state["ExitCode"] == 143, engine.docker("logs", name, timeout_s=30, check=False).stderr[-1000:]
        assert not state["OOMKilled"]
        report = json.loads((rig_out / "controller.json").read_text())
        assert report["stopped_by"] == "SIGTERM"
    finally:
        engine.docker("rm", "-f", name, timeout_s=60, check=False)


def test_docker_stop_of_a_running_emulator_keeps_its_log_and_report_and_the_recorder_sees_the_end(
    engine: Engine, image: str, project: str, rig_out: Path
) -> None:
    # Real time, 5 s of scenario: long enough to stop it in the middle.
    env = _compose_env(image, rig_out, ETCS_SCENARIO="scenarios/case3.yaml", ETCS_CLOCK="realtime")
    up = _compose(engine, project, env, "--profile", "multicast", "up", "-d", "--wait", "--wait-timeout", "120")
    assert up.returncode == 0, up.stderr[-2000:]
    emulator = f"{project}-emulator-1"
    time.sleep(1.0)
    engine.docker("stop", "--time", "20", emulator, timeout_s=60)
    assert _state(engine, emulator)["ExitCode"] == 143

    report = json.loads((rig_out / "emulator" / "report.json").read_text())
    assert report["completed"] is False and report["stopped_by"] == "SIGTERM"
    assert 0 < report["rows"] < 5000
    # The recorder and the ECU notice the silence and end on their own, 0 each.
    for service in ("recorder", "controller"):
        container = f"{project}-{service}-1"
        _wait_for(f"{service} to exit", lambda c=container: _state(engine, c)["Status"] == "exited", 60)
        assert _state(engine, container)["ExitCode"] == 0
    # Both logs are whole: every line parses (no --skip-bad), and each holds the statuses the run sent.
    for log in (rig_out / "emulator" / "bus.log", rig_out / "rig.log"):
        judged = subprocess.run(
            [sys.executable, "-m", "hil.cli", "report", str(log), "--out", str(rig_out / f"judged-{log.stem}"),
             "--no-plot", "--quiet"],
            capture_output=True, text=True, timeout=300, check=False, cwd=ROOT,
        )  # fmt: skip
        assert judged.returncode in (0, 1), judged.stderr[-1000:]
        judged_report = json.loads((rig_out / f"judged-{log.stem}" / "report.json").read_text())
        assert judged_report["rows"] >= report["rows"] - 2


# --- the vcan profile: checked as configuration here; it needs a host with vcan0 to run ---------------


def test_the_vcan_profile_puts_the_same_nodes_on_the_hosts_socketcan_interface(engine: Engine) -> None:
    env = {"ETCS_CAN_CHANNEL": "vcan7"}
    out = _compose(engine, "etcs-config", env, "--profile", "vcan", "config", "--format", "json",
                   timeout_s=60, check=True).stdout  # fmt: skip
    services = json.loads(out)["services"]
    assert set(services) == {"recorder-vcan", "controller-vcan", "emulator-vcan"}
    for name, service in services.items():
        assert service["network_mode"] == "host", name
        command = " ".join(service["command"])
        assert "-i socketcan -c vcan7" in command, command
    assert services["emulator-vcan"]["depends_on"]["controller-vcan"]["condition"] == "service_healthy"
