"""Compatibility path: the observation features live in :mod:`fedrl.env.features`."""

from fedrl.env.features import CLIP, ObservationBuilder, ObsInputs

__all__ = ["CLIP", "ObsInputs", "ObservationBuilder"]
