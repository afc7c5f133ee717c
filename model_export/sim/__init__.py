"""Physics-simulated RGB-D bin-picking scenes (pybullet + its CPU TinyRenderer).

``mmrnet sim`` writes the dataset layout of docs/contracts.md section 1. The pieces:

- :mod:`model_export.sim.pools`: object pools, splits, materials (no pybullet needed).
- :mod:`model_export.sim.plan`: what one scene is (world, objects, camera, light), drawn as numbers.
- :mod:`model_export.sim.cell`: a simulated cell: fixed mount, tote, light and product catalogue.
- :mod:`model_export.sim.scene`: drop, settle and render one planned scene in a pybullet client.
- :mod:`model_export.sim.sensor`: the depth-sensor model and image-space material effects (numpy).
- :mod:`model_export.sim.writer`: parallel, resumable, deterministic dataset generation.
- :mod:`model_export.sim.preview`: a contact sheet for a person to look at.
- :mod:`model_export.sim.cli`: the ``mmrnet sim`` subcommand.
"""

from model_export.sim.pools import MATERIALS, POOLS, SPLITS, pool_for_split

__all__ = ["MATERIALS", "POOLS", "SPLITS", "pool_for_split"]
