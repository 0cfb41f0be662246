"""Flattening stage: centre line, camera registration and conformal flattening (Ricci flow).

Builds on :mod:`latticecad.rendering`. Its functions arrive with the flattening
issue; the package exists now so that the import root is complete.
"""

__all__: list[str] = []
