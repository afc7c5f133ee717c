"""A trained model as the shipped artifact: ``graph`` exports it to ONNX and checks it against
eager torch, ``card`` writes its model card (provenance, and what later commands measure);
``cli`` is ``mmrnet export``."""
