"""Fixtures: the `wtao` command the Python results are compared with, and small systems."""

import os
import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
SMALL = ROOT / "crates" / "wtao-cli" / "tests" / "data" / "small.toml"


def _cli_path():
    explicit = os.environ.get("WTAO_BIN")
    if explicit:
        return pathlib.Path(explicit)
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    built = target / "release" / "wtao"
    if built.is_file():
        return built
    found = shutil.which("wtao")
    if found:
        return pathlib.Path(found)
    raise RuntimeError(
        "the wtao command is needed to compare against: cargo build --release -p wtao-cli, "
        "or set WTAO_BIN"
    )


@pytest.fixture(scope="session")
def cli():
    """Runs the `wtao` command; returns its CompletedProcess (stdout as text)."""
    path = _cli_path()

    def run(*args, check=True):
        done = subprocess.run([str(path), *map(str, args)], capture_output=True, text=True)
        if check and done.returncode != 0:
            raise AssertionError(f"wtao {' '.join(map(str, args))}: {done.stderr}")
        return done

    return run


@pytest.fixture(scope="session")
def small():
    """The CLI tests' small system (1.5 m, 12x12 tweeter, 5x5 woofer, 8x8 sensor)."""
    return SMALL


@pytest.fixture(scope="session")
def shaneao():
    import wtao

    return wtao.Design.from_preset("shaneao")
