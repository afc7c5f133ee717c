"""Labelling round trip for a new cell: captured frames out to a labelling tool as a COCO job
with the service's masks as drafts (``job.py``, ``mmrnet label-export``), the tool's COCO export
back in as the dataset layout ``mmrnet train`` and ``mmrnet eval`` read, split by scene
(``ingest.py``, ``mmrnet label-import``). Mask <-> polygon/RLE work is in ``geometry.py``.
Torch-free: numpy, OpenCV and pycocotools only (docs/cell.md)."""
