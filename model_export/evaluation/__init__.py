"""Measuring a model: ``metrics`` (COCO AP per condition and MC scores, what training's validation
and the study measure too) through a predictor (``predict``: eager torch or the service's ONNX
runner); ``cli`` is ``mmrnet eval``, ``shapes_cli`` ``mmrnet eval-shapes`` (``shapes``: AP and
call time at other camera shapes)."""
