"""The ``oluc`` application: command line, live tracking, viewer, reports. Wires ``models`` to ``fusion``."""

from importlib.metadata import PackageNotFoundError, version


def installed_version() -> str:
    """The installed distribution's version (pyproject.toml); a source tree that is not installed says so."""
    try:
        return version("oluc")
    except PackageNotFoundError:
        return "(not installed)"
