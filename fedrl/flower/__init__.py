"""BR-FedMAPPO on Flower: the same training across processes and machines.

Each microgrid is a Flower ``ClientApp`` (:mod:`fedrl.flower.client`): it keeps its private
heads, optimiser, observation normaliser and metrics in its own state folder, steps its own
microgrid against the tie schedule the server publishes for the round (scheduled ties: see
:mod:`fedrl.env.core`), and sends back only its flattened encoder update with
``(R_i, eta_q,i, n_i)``. The ``ServerApp`` (:mod:`fedrl.flower.server`) runs a Flower
``Strategy`` around the in-process engine's server code (:class:`fedrl.train.server.Server`:
every aggregation rule, the simulated Byzantine clients, the DP accountant) and writes the run
folder and its per-round checkpoints. :mod:`fedrl.flower.simulation` runs both through
``flwr.simulation.run_simulation`` (``brfed train --engine flower``); :mod:`fedrl.flower.app`
is the module a Flower App bundle names for ``flwr run`` on a real deployment;
:mod:`fedrl.flower.localhost` runs such a deployment on one machine (a SuperLink and one
SuperNode per MG as subprocesses), :mod:`fedrl.flower.credentials` writes the TLS
certificates and SuperNode keys of a deployment with authenticated SuperNodes, and
:mod:`fedrl.flower.faults` holds the fault drills.

The wire protocol (what each message holds) is in :mod:`fedrl.flower.protocol`. Only this
package imports ``flwr`` (an import-linter contract); it needs the ``flower`` extra
(``pip install 'brfedmappo[flower]'``, Python >= 3.11).
"""

from __future__ import annotations

FLOWER_HINT = ("the Flower engine needs the flower extra: pip install 'brfedmappo[flower]' "
               "(Python >= 3.11)")


def flwr_available() -> bool:
    """Whether ``flwr`` (with the simulation engine) can be imported."""
    import importlib.util
    return importlib.util.find_spec("flwr") is not None and \
        importlib.util.find_spec("ray") is not None
