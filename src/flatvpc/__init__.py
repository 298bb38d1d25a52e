"""flatvpc: real-time visual predictive control of a mobile robot seen by a fixed camera."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("flatvpc")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
