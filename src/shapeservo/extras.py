"""The optional dependencies and the extras that install them: a stage or option that needs one
says so before any work (``require``), not with an ImportError after a task was built or an
exploration ran."""

from __future__ import annotations

import sys
from importlib.util import find_spec

from shapeservo.errors import MissingExtra

# top-level module -> the extra of pyproject.toml that installs it
EXTRA_OF = {
    "torch": "learn",
    "sklearn": "learn",
    "optuna": "learn",
    "rosbags": "hardware",
    "pyrealsense2": "hardware",
    "rtde_control": "hardware",  # ur_rtde's two modules
    "rtde_receive": "hardware",
    "rerun": "rerun",
    "ray": "ray",
}


def installed(module: str) -> bool:
    """Whether ``module`` (a top-level name) can be imported: imported already (a stand-in put in
    sys.modules too; None there means blocked), or found on the path."""
    if module in sys.modules:
        return sys.modules[module] is not None
    return find_spec(module) is not None


def missing(modules: tuple[str, ...]) -> list[str]:
    """The ``modules`` (top-level names, keys of EXTRA_OF) that cannot be imported here."""
    return [m for m in modules if not installed(m)]


def _extras(modules: tuple[str, ...] | list[str]) -> str:
    """"hardware,learn": the extras that install ``modules``, sorted, comma-separated."""
    return ",".join(sorted({EXTRA_OF[m] for m in modules}))


def install_hint(modules: tuple[str, ...]) -> str:
    """"needs shapeservo[learn]", for ``modules`` of one or more extras ("" for none)."""
    return f"needs shapeservo[{_extras(modules)}]" if modules else ""


def require(what: str, *modules: str) -> None:
    """MissingExtra naming ``what`` (a stage, a flag), the modules it lacks and the pip command,
    unless every one of ``modules`` can be imported."""
    absent = missing(modules)
    if absent:
        raise MissingExtra(f"{what} needs {', '.join(absent)}, which is not installed: "
                           f"pip install 'shapeservo[{_extras(absent)}]'")
