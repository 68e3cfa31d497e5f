"""usdfog: make a USD shot's fog and lights look like a reference image."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("usdfog")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
