"""Flattening: the colon centre line and cameras, and conformal flattening (ch. 5.1-5.2).

So far: the centre line (:func:`extract_centreline`); the Ricci-flow flattening follows.
"""

from .centreline import CentreLine, CentreLineError, extract_centreline

__all__ = ["CentreLine", "CentreLineError", "extract_centreline"]
