"""Everything that touches pxr lives in this package: `read` (stage -> plain scene) and, for the
fit, the module that writes override layers.

Importing it registers usdfog's codeless schema plugin, before any stage is opened: a plugin
registered after the first stage leaves its types unknown (see schemas/README.md).
"""

import importlib.resources

from pxr import Plug

_SCHEMAS = importlib.resources.files("usdfog.schemas")
Plug.Registry().RegisterPlugins(str(_SCHEMAS / "plugInfo.json"))
