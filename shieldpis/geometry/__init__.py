"""Overlap and margin kernels for oriented boxes: ``sat`` (numpy, vectorised) and ``fcl`` (python-fcl)."""
