"""The federation library, numpy only (no torch: a deployment's server side stays light):
the aggregation rules (:mod:`fedrl.federation.aggregation`), Byzantine clients
(:mod:`fedrl.federation.byzantine`) and differential privacy with its accountant
(:mod:`fedrl.federation.privacy`). The old paths ``fedrl.aggregation``, ``fedrl.byzantine`` and
``fedrl.privacy`` are the same modules."""
