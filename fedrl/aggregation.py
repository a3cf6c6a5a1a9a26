"""Public path kept for users\' scripts: this name is the module
:mod:`fedrl.federation.aggregation`."""

import sys

from fedrl.federation import aggregation as _module

sys.modules[__name__] = _module
