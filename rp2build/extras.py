"""Optional dependencies: which extra of the package provides which module, and one clear line when it is missing.

The core install (``pip install rp2build``) is what ``rp2build run`` on a Waymo v2 root, ``verify`` and
``preview`` need. Everything else is an extra (``pyproject.toml``): ``synth`` (open3d, the synthetic generator's
ray caster), ``mcap`` (MCAP input and export), ``dask`` (``--executor dask``), ``train`` (torch). Code that needs
one imports it inside the function that uses it, through :func:`require`, so the core import stays light.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from rp2build.errors import Rp2Error

#: Top-level module name -> the extra that installs it.
EXTRA_OF_MODULE: dict[str, str] = {
    "open3d": "synth",
    "mcap": "mcap",
    "mcap_protobuf": "mcap",
    "mcap_ros2": "mcap",
    "foxglove_schemas_protobuf": "mcap",
    "google": "mcap",  # google.protobuf comes with the MCAP protobuf packages
    "dask": "dask",
    "distributed": "dask",
    "torch": "train",
}


class MissingExtraError(Rp2Error):
    """An optional dependency is not installed; the message names the extra to install, in one line."""


def install_hint(extra: str) -> str:
    """The pip command that installs ``extra``."""
    return f"pip install 'rp2build[{extra}]'"


def missing_extra_message(module: str, extra: str, what: str = "") -> str:
    """``<what> needs <module>: pip install 'rp2build[<extra>]'`` (one line)."""
    return f"{what or 'this command'} needs {module}: {install_hint(extra)}"


def require(module: str, extra: str, what: str = "") -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming the extra that provides it.

    Args:
        module: dotted module name (``"open3d"``, ``"dask.distributed"``).
        extra: the package extra that installs it (``"synth"``).
        what: the feature that needs it, for the message (default "this command").

    Returns:
        The imported module.

    Raises:
        MissingExtraError: the module (or one of its own dependencies) cannot be imported.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(f"{missing_extra_message(module, extra, what)} ({exc})") from exc


def extra_for_missing(exc: ImportError) -> str | None:
    """The extra that provides the module an ``ImportError`` could not find, None when it is not an extra's."""
    name = getattr(exc, "name", None) or ""
    return EXTRA_OF_MODULE.get(name.split(".")[0])
