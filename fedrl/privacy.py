"""Public path kept for users\' scripts: this name is the module
:mod:`fedrl.federation.privacy`."""

import sys

from fedrl.federation import privacy as _module

sys.modules[__name__] = _module
