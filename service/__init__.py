"""The servo loop, controllers, safety, telemetry, configuration, CLI and API."""

from importlib.metadata import PackageNotFoundError, version

try:
    # The one place the version is written is pyproject.toml; the installed metadata has it.
    __version__ = version("contiq")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
