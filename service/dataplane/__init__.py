"""The dataplane: a segment request's domain steps between HTTP and the model.

No FastAPI or starlette here: ``service/api`` parses the form, calls :func:`run_segment` in its
inference pool, maps :class:`~service.dataplane.errors.InputError` to HTTP and builds the
response from the :class:`~service.dataplane.result.SegmentResult`.

- ``decode``: upload bytes -> arrays, header checks before the full decode
- ``inputs``: per modality, decode -> sensor health -> model input (side by side)
- ``conditions``: health -> condition (``decide_condition``)
- ``model``: the ``SegmentationModel`` protocol the model is used through
- ``postprocess``: a pass -> detections at the upload size (``detections_at``), MC
  (``consistency``)
- ``rle``: masks pasted crop-wise straight to COCO RLE
- ``safety``: pick-safety reasons
- ``geometry``: the 3D step (calibration, centroid, extent, pick point per object; pick order)
- ``segment``: the steps in order (``run_segment``)
- ``result``: the request's params and result
- ``overlay``: the PNG overlay (``overlay_verdict``: its operator view; ``overlay_masks``: what
  both draw with); ``window``: the last N results, for the dashboard
- ``capture``: the optional capture of flagged and sampled requests (``capture_store``: its
  bounded folder in the dataset layout)
- ``timing``: wall time per stage; ``errors``: the dataplane's errors
"""
