"""Detection stage: electronic biopsy image, PCA clustering and false-positive reduction.

Builds on :mod:`latticecad.rendering`. Its functions arrive with the detection
issue; the package exists now so that the import root is complete.
"""

__all__: list[str] = []
