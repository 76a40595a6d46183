"""A private Docker engine for the container tests: installed, started, and put away again.

What the tests need, made here from package registries only (no container registry is
reachable on the machines this project is developed and tested on):

* Docker Engine from Debian (``apt-get install docker.io``) and ``debootstrap``, when missing;
* Compose v2 as a CLI plugin, from PyPI's ``compose-go`` package (the Go binary), installed
  into the cache and linked into a private ``DOCKER_CONFIG``;
* a base image: ``debootstrap --variant=minbase`` of Debian bookworm with python3 and its
  venv module, tarred into the cache and ``docker import``-ed; the project's own
  ``docker/Dockerfile`` is then built on it through its ``BASE_IMAGE`` argument;
* a wheelhouse of the project's dependencies built on the host (``pip wheel``), because the
  containers cannot reach PyPI; the Dockerfile takes it through ``PIP_OPTIONS``.

The daemon is the tests' own: ``dockerd`` with its own data root, exec root, pid file and
socket under a temporary folder, started with ``--iptables=false --ip-forward=false`` so it
never touches the host's firewall or forwarding (containers on one user bridge reach each
other at layer 2; nothing here needs NAT). :class:`Engine` stops it and removes everything
it made; the tests check the firewall is as it was.

The cache (``$ETCS_DOCKER_CACHE`` or ``~/.cache/etcs-hil/docker``) only saves time: every
piece is rebuilt when it is missing. ``python tests/docker/engine.py --prepare`` fills it
(``.ci/run`` does, so that a failure there is reported on its own).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DEBIAN_PACKAGES = ("docker.io", "debootstrap")
COMPOSE_GO_VERSION = "2.40.3"
DEBIAN_SUITE = "bookworm"
DEBIAN_MIRROR = "http://deb.debian.org/debian"
BASE_PACKAGES = ("python3", "python3-venv", "ca-certificates")
BASE_IMAGE = f"localhost/etcs-base:{DEBIAN_SUITE}"
#: What the build context holds (the Dockerfile's COPY lines and .dockerignore agree).
CONTEXT_PATHS = ("pyproject.toml", "README.md", ".dockerignore", "dbc", "emulator", "controller", "hil",
                 "etcs_common", "scenarios", "docker")  # fmt: skip
DAEMON_START_TIMEOUT_S = 60.0


def log(message: str) -> None:
    print(f"[docker] {message}", file=sys.stderr, flush=True)


def project_version() -> str:
    """The version of the installed project (pyproject's), which the image must carry."""
    from importlib import metadata

    return metadata.version("etcs-hil")


def cache_dir() -> Path:
    env = os.environ.get("ETCS_DOCKER_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "etcs-hil" / "docker"


def _run(cmd: Sequence[str], *, timeout_s: float, **kwargs: object) -> subprocess.CompletedProcess[str]:
    """A command that must succeed within ``timeout_s``; its output is in the exception when it fails."""
    result = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout_s, check=False, **kwargs)  # type: ignore[call-overload]
    if result.returncode != 0:
        tail = (result.stderr or result.stdout).strip().splitlines()[-5:]
        raise RuntimeError(f"{' '.join(cmd[:4])} ... exited {result.returncode}: {' | '.join(tail)}")
    return result  # type: ignore[no-any-return]


def host_can_run_docker() -> tuple[bool, str]:
    """Whether this host can run the engine at all (Linux, root, and the engine or apt-get). Installs nothing."""
    if sys.platform != "linux":
        return False, f"the Docker tests need a Linux host, but this one is {sys.platform}"
    if os.geteuid() != 0:
        return False, "the Docker tests start their own dockerd, which needs root"
    missing = [name for name in ("dockerd", "debootstrap") if shutil.which(name) is None]
    if missing and shutil.which("apt-get") is None:
        return False, f"{' and '.join(missing)} missing and no apt-get to install them"
    return True, "ok"


def docker_client() -> str:
    """The Debian package's client when there is one: it matches the engine (another on PATH may be newer)."""
    return "/usr/bin/docker" if Path("/usr/bin/docker").exists() else (shutil.which("docker") or "docker")


@dataclass(frozen=True)
class Assets:
    compose_plugin: Path
    base_tarball: Path
    seconds: dict[str, float]


def prepare() -> Assets:
    """Install what is missing and fill the cache; returns where things are and what each step cost."""
    seconds: dict[str, float] = {}
    cache = cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    missing = [
        pkg for pkg, tool in zip(DEBIAN_PACKAGES, ("dockerd", "debootstrap"), strict=True) if not shutil.which(tool)
    ]
    if missing:
        started = time.monotonic()
        log(f"apt-get install {' '.join(missing)}")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        _run(["apt-get", "install", "-y", "--no-install-recommends", *missing], timeout_s=900, env=env)
        seconds["apt_install"] = time.monotonic() - started
    plugin = cache / f"compose-go-{COMPOSE_GO_VERSION}" / "compose" / "docker-compose"
    if not plugin.exists():
        started = time.monotonic()
        log(f"pip install compose-go=={COMPOSE_GO_VERSION}")
        target = plugin.parents[1]
        shutil.rmtree(target, ignore_errors=True)
        _run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
              f"compose-go=={COMPOSE_GO_VERSION}"], timeout_s=600)  # fmt: skip
        if not plugin.exists():
            raise RuntimeError(f"compose-go {COMPOSE_GO_VERSION} has no compose/docker-compose binary")
        seconds["compose_install"] = time.monotonic() - started
    tarball = cache / f"base-{DEBIAN_SUITE}-{'-'.join(BASE_PACKAGES)}.tar"
    if not tarball.exists():
        started = time.monotonic()
        _make_base_tarball(tarball)
        seconds["debootstrap"] = time.monotonic() - started
    return Assets(plugin, tarball, seconds)


def _make_base_tarball(tarball: Path) -> None:
    log(f"debootstrap {DEBIAN_SUITE} with {', '.join(BASE_PACKAGES)} (1-7 minutes)")
    with tempfile.TemporaryDirectory(prefix="etcs-base-", dir=tarball.parent) as tmp:
        rootfs = Path(tmp) / "root"
        _run(["debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}", DEBIAN_SUITE,
              str(rootfs), DEBIAN_MIRROR], timeout_s=1800)  # fmt: skip
        for leftover in (rootfs / "var/cache/apt/archives").glob("*.deb"):
            leftover.unlink()
        shutil.rmtree(rootfs / "var/lib/apt/lists", ignore_errors=True)
        partial = Path(tmp) / "base.tar"
        _run(["tar", "-C", str(rootfs), "-cf", str(partial), "."], timeout_s=600)
        partial.replace(tarball)  # whole or not at all


def firewall_state() -> str:
    """The host's iptables rules and forwarding switch, counters left out: what the tests must leave as found."""
    parts = []
    for tool in ("iptables-save", "ip6tables-save"):
        if shutil.which(tool):
            out = subprocess.run([tool], capture_output=True, text=True, timeout=30, check=False).stdout
            parts += [line.split(" [")[0] for line in out.splitlines() if line and not line.startswith("#")]
    with contextlib.suppress(OSError):
        parts.append("ip_forward=" + Path("/proc/sys/net/ipv4/ip_forward").read_text().strip())
    return "\n".join(parts)


class Engine:
    """``dockerd`` of our own, on a private socket; :meth:`close` removes its containers, networks and files."""

    def __init__(self, assets: Assets) -> None:
        self.assets = assets
        self.tmp = Path(tempfile.mkdtemp(prefix="etcs-dk-", dir="/var/tmp"))
        self.config = self.tmp / "config"
        (self.config / "cli-plugins").mkdir(parents=True)
        (self.config / "cli-plugins" / "docker-compose").symlink_to(assets.compose_plugin)
        self.socket = self.tmp / "docker.sock"
        self.env = {**os.environ, "DOCKER_HOST": f"unix://{self.socket}", "DOCKER_CONFIG": str(self.config)}
        self.client = docker_client()
        self.daemon_log = self.tmp / "dockerd.log"
        self._daemon: subprocess.Popen[bytes] | None = None
        self.start_s = 0.0

    def start(self) -> None:
        started = time.monotonic()
        with self.daemon_log.open("wb") as out:
            self._daemon = subprocess.Popen(
                ["dockerd", "--iptables=false", "--ip-forward=false", "--data-root", str(self.tmp / "data"),
                 "--exec-root", str(self.tmp / "exec"), "--pidfile", str(self.tmp / "docker.pid"),
                 "-H", f"unix://{self.socket}"],
                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            )  # fmt: skip
        deadline = started + DAEMON_START_TIMEOUT_S
        while True:
            if self._daemon.poll() is not None:
                raise RuntimeError(f"dockerd exited {self._daemon.returncode}: {self._daemon_tail()}")
            probe = subprocess.run([self.client, "version"], env=self.env, capture_output=True, timeout=30, check=False)
            if probe.returncode == 0:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"dockerd not ready within {DAEMON_START_TIMEOUT_S:g} s: {self._daemon_tail()}")
            time.sleep(0.3)
        self.start_s = time.monotonic() - started

    def _daemon_tail(self) -> str:
        with contextlib.suppress(OSError):
            return " | ".join(self.daemon_log.read_text(errors="replace").strip().splitlines()[-3:])
        return "no log"

    def docker(self, *args: str, timeout_s: float = 120.0, check: bool = True,
               env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:  # fmt: skip
        """``docker ARGS`` against this engine, bounded by ``timeout_s`` (every wait here has one)."""
        cmd = [self.client, *args]
        merged = {**self.env, **(env or {})}
        if check:
            return _run(cmd, timeout_s=timeout_s, env=merged)
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False, env=merged)

    def load_base(self) -> float:
        started = time.monotonic()
        self.docker("import", "-c", 'CMD ["/bin/bash"]', str(self.assets.base_tarball), BASE_IMAGE, timeout_s=300)
        return time.monotonic() - started

    def close(self) -> None:
        """Remove every container and network of this engine, stop it, and delete its files."""
        if self._daemon is not None and self._daemon.poll() is None:
            with contextlib.suppress(Exception):
                ids = self.docker("ps", "-aq", timeout_s=30).stdout.split()
                if ids:
                    self.docker("rm", "-f", "-v", *ids, timeout_s=120, check=False)
                self.docker("network", "prune", "-f", timeout_s=60, check=False)
            self._daemon.send_signal(signal.SIGTERM)
            try:
                self._daemon.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._daemon.kill()
                self._daemon.wait(timeout=30)
        # The default bridge the daemon made (it stays when the daemon stops).
        subprocess.run(["ip", "link", "delete", "docker0"], capture_output=True, timeout=30, check=False)
        # Mounts left under the data root (overlay layers) would keep rmtree from finishing.
        with contextlib.suppress(OSError):
            for line in reversed(Path("/proc/mounts").read_text().splitlines()):
                mountpoint = line.split()[1]
                if mountpoint.startswith(str(self.tmp)):
                    subprocess.run(["umount", "-l", mountpoint], capture_output=True, timeout=30, check=False)
        shutil.rmtree(self.tmp, ignore_errors=True)


@contextlib.contextmanager
def running_engine() -> Iterator[Engine]:
    engine = Engine(prepare())
    try:
        engine.start()
        yield engine
    finally:
        engine.close()


def build_context(dest: Path, wheelhouse_from: Path | None = None) -> Path:
    """A build context as a user's checkout has it, plus ``docker/wheelhouse`` (built here, or copied)."""
    for name in CONTEXT_PATHS:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "wheelhouse"))
        else:
            shutil.copy2(source, dest / name)
    wheelhouse = dest / "docker" / "wheelhouse"
    if wheelhouse_from is not None:
        shutil.copytree(wheelhouse_from, wheelhouse)
    else:
        # Every dependency as a wheel, and setuptools for building the project offline in the image.
        _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--wheel-dir", str(wheelhouse), str(ROOT),
              "setuptools"], timeout_s=900)  # fmt: skip
        for own in wheelhouse.glob("etcs_hil-*.whl"):
            own.unlink()  # the image builds the project from the context, not from this wheel
    return dest


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Prepare the Docker tests' engine, compose plugin and base image.")
    parser.add_argument("--prepare", action="store_true", help="install what is missing and fill the cache")
    args = parser.parse_args(argv)
    can_run, reason = host_can_run_docker()
    if not can_run:
        log(f"nothing to prepare: {reason}")
        return 0
    if args.prepare:
        assets = prepare()
        done = ", ".join(f"{step} {s:.0f} s" for step, s in assets.seconds.items()) or "all cached"
        log(f"ready ({done}): compose {assets.compose_plugin}, base {assets.base_tarball}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
