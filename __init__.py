"""zenform: asynchronous multi-robot formation control over Eclipse Zenoh.

The one name a user imports. Its subpackages are the repository's top-level folders:

- ``zenform.agents`` — the robot: the control law (pure), its neighbour table, the
  asyncio agent runtime;
- ``zenform.world`` — kinematics, range-limited delivery, faults, the broker and the
  simulators;
- ``zenform.transport`` — Zenoh: key expressions, the codec, sessions, the bridge (the
  only subpackage that imports zenoh);
- ``zenform.experiments`` — configs, the command line, sweeps, analysis and figures.

Imports point one way, experiments → world → agents → transport (docs/architecture.md).
The few names below are the ones a script needs; they load their subpackage on first use,
so ``import zenform`` stays cheap.

Example::

    import zenform

    config = zenform.load_config("experiments/configs/paper_fig2.toml", ["seed=3"])
    summary = zenform.run_sim(config, None)
"""

from __future__ import annotations

import importlib
import importlib.metadata
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from zenform.experiments.errors import ConfigError, ExperimentError
    from zenform.experiments.run.config import Config, load_config
    from zenform.experiments.run.simulate import run_sim

__all__ = ["Config", "ConfigError", "ExperimentError", "__version__", "load_config", "run_sim"]

try:
    __version__ = importlib.metadata.version("zenform")
except importlib.metadata.PackageNotFoundError:  # run from a checkout that is not installed
    __version__ = "0+unknown"

_LAZY: dict[str, str] = {
    "Config": "zenform.experiments.run.config",
    "load_config": "zenform.experiments.run.config",
    "run_sim": "zenform.experiments.run.simulate",
    "ConfigError": "zenform.experiments.errors",
    "ExperimentError": "zenform.experiments.errors",
}


def __getattr__(name: str) -> Any:
    """Load one of the public names from its subpackage on first use."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'zenform' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
