"""wtao: woofer-tweeter adaptive-optics control (Gavel & Norton 2014) for Python.

The Rust library's functions on numpy arrays: build a system (`Design`), analyse its loop
(`stability`), run its real-time controller (`Controller`), close the loop through turbulence
(`simulate`, the numbers of `wtao simulate`; `aot=` writes ESO AOT telemetry), identify and tune
the loop from its telemetry (`identify`, the figures of `wtao identify --json`), and run parameter
sweeps on Dask (`sweep`). Errors raise `WtaoError`, a `ValueError`, with the CLI's message.
"""

from ._native import (
    Controller,
    Design,
    Run,
    WtaoError,
    __version__,
    identify,
    preset_toml,
    presets,
    simulate,
    stability,
)
from .sweep import sweep, summary_row

__all__ = [
    "Controller",
    "Design",
    "Run",
    "WtaoError",
    "__version__",
    "identify",
    "preset_toml",
    "presets",
    "simulate",
    "stability",
    "summary_row",
    "sweep",
]
