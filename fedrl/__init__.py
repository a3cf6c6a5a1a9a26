"""fedrl: the top layer of the toolkit — the PettingZoo cluster environment (:mod:`fedrl.env`),
the federation library (:mod:`fedrl.federation`), the learner (:mod:`fedrl.agent`), training
(:mod:`fedrl.train`), the studies and the ``brfed`` command line (:mod:`fedrl.cli`).

``from fedrl import make_env`` works without importing the environment's dependencies on
``import fedrl`` (they load on first use).
"""

from __future__ import annotations


def __getattr__(name: str):
    if name == "make_env":
        from fedrl.env import make_env
        return make_env
    raise AttributeError(f"module 'fedrl' has no attribute {name!r}")


__all__ = ["make_env"]
