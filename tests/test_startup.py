"""Start-up: what the console entry point and a command import (checked in sys.modules of a fresh process, not timed).

The heavy packages load only for the commands that use them: matplotlib to plot, numba to
compile or load the kernels, aiohttp for the live rig, dask for sweeps on a cluster.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, SCENARIOS

#: Never imported by ``import hil.cli`` nor by ``etcs-hil --version``.
HEAVY = ("matplotlib", "numba", "llvmlite", "aiohttp", "dask", "distributed", "scipy", "pandas", "pyarrow", "numpy",
         "can", "cantools", "yaml", "importlib.metadata")  # fmt: skip
#: Never imported by a lock-step ``run --no-plot`` short enough for the pure-Python integrator.
NOT_FOR_A_SHORT_RUN = ("matplotlib", "numba", "llvmlite", "aiohttp", "dask", "distributed", "scipy", "pandas")


def _imported_after(code: str) -> list[str]:
    """The top-level modules of HEAVY (and the rest) that ``code`` left in sys.modules of a fresh interpreter."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=120,
                          check=True)  # fmt: skip
    return list(json.loads(done.stdout.strip().splitlines()[-1]))


def test_importing_the_cli_imports_nothing_heavy() -> None:
    loaded = _imported_after("import hil.cli")
    assert [name for name in HEAVY if name in loaded] == []


def test_version_builds_no_parser_and_imports_nothing_heavy() -> None:
    loaded = _imported_after("from hil.cli import main\nassert main(['--version']) == 0")
    assert [name for name in HEAVY if name in loaded] == []
    assert "hil.commands.run" not in loaded and "emulator.runner" not in loaded


@pytest.mark.parametrize("argv", [["--version"], ["--debug", "--version"]])
def test_version_says_what_argparse_would(argv: list[str], capsys) -> None:
    from importlib import metadata

    from hil.cli import main

    assert main(argv) == 0
    assert capsys.readouterr().out == f"etcs-hil {metadata.version('etcs-hil')}\n"


def test_the_fast_version_reader_agrees_with_importlib_metadata() -> None:
    from importlib import metadata

    from etcs_common.cli import project_version

    assert project_version() == metadata.version("etcs-hil")


def test_a_short_run_without_a_plot_imports_no_plotting_compiler_server_or_cluster(tmp_path: Path) -> None:
    out = tmp_path / "out"
    code = (f"from hil.cli import main\nassert main(['run', {str(SCENARIOS / 'case1.yaml')!r}, '--duration', '0.05', "
            f"'--no-plot', '--quiet', '--out', {str(out)!r}]) == 0")  # fmt: skip
    loaded = _imported_after(code)
    assert "hil.rig.closed_loop" in loaded and (out / "bus.log").exists()  # it ran
    assert [name for name in NOT_FOR_A_SHORT_RUN if name in loaded] == []


def test_a_subcommands_parser_imports_nothing_heavy_but_yaml() -> None:
    """Building one subcommand's parser (all main builds) loads no numpy, python-can, cantools nor numba."""
    from hil.cli import COMMANDS

    code = "import hil.cli\n" + "".join(f"hil.cli._parser({name!r})\n" for name in COMMANDS) + "hil.cli._parser()"
    loaded = _imported_after(code)
    assert [name for name in HEAVY if name in loaded and name != "yaml"] == []  # yaml: the laws' parameter files


def test_simulate_imports_neither_python_can_nor_cantools(tmp_path: Path) -> None:
    """An offline run has no bus: python-can and cantools (0.15 s here) stay out of it."""
    code = (f"from hil.cli import main\nassert main(['simulate', {str(SCENARIOS / 'case1.yaml')!r}, '--duration', "
            f"'0.05', '--no-plot', '--quiet', '--out', {str(tmp_path / 'out')!r}]) == 0")  # fmt: skip
    loaded = _imported_after(code)
    assert (tmp_path / "out" / "trace.csv").exists()
    assert [name for name in ("can", "cantools", "dbc.contract", "matplotlib", "scipy") if name in loaded] == []


def test_the_dbc_package_gives_its_names_when_asked() -> None:
    """``import dbc`` loads nothing heavy; ``dbc.Contract`` and the rest load the contract then."""
    loaded = _imported_after("import dbc, dbc.names")
    assert "dbc.contract" not in loaded and "cantools" not in loaded
    import dbc
    from dbc.contract import Contract

    assert dbc.Contract is Contract and dbc.STATUS == "ETC_Status" and callable(dbc.crc8_j1850)
    with pytest.raises(AttributeError):
        _ = dbc.nosuch
