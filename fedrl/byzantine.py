"""Public path kept for users\' scripts: this name is the module
:mod:`fedrl.federation.byzantine`."""

import sys

from fedrl.federation import byzantine as _module

sys.modules[__name__] = _module
