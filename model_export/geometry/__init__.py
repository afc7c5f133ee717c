"""The served 3D (centroids, normals) measured against the simulator's ground truth: ``cli`` is
``mmrnet geometry-eval``."""
