"""Segmentation stage: electronic cleansing, topology cleanup and the colon wall surface.

Builds on :mod:`latticecad.rendering`. Its functions arrive with the
segmentation issue; the package exists now so that the import root is complete.
"""

__all__: list[str] = []
