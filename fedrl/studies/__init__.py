"""The paper's studies: each a function over environments or finished runs that writes a
table and a figure. :mod:`fedrl.studies.byzantine`: the aggregation rules under Byzantine
clients on synthetic updates (``fig:bzt``)."""

from fedrl.studies.byzantine import RULE_SETTINGS, byzantine_study, plot_byzantine

__all__ = ["RULE_SETTINGS", "byzantine_study", "plot_byzantine"]
