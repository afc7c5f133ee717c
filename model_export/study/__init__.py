"""Reproduce the paper's study (Tables 1-5, Figure 1) on this project's data, from checkpoints.

Finds a checkpoint per variant (``--runs DIR/VARIANT/last.pt`` or ``--checkpoint V=PATH``),
trains the missing comparison variants with ``--train`` (the training loop of ``mmrnet train``,
same data, schedule and seed), evaluates what exists and writes a Markdown report, JSON and
figures. Every number in the report is measured here; missing variants are reported as "not
trained".

Tables A and B compare runs of one common schedule (``gated`` is the method); the bundled
service model ``default`` has its own, longer schedule, so it is an extra, labelled row there and
the model of Table C, the reliability analysis, the threshold, the faults and the gate maps::

    mmrnet study --train --runs runs/study --checkpoint default=runs/default/bundled_step6000.pt \
        --train-steps 1000 --data-root data --out docs/study --limit 100 --train-scenes 100 \
        --fault-scenes 25 --threads 2

``default`` is the bundled model's checkpoint, trained by the command recorded in
models/mmrnet_default.json; ``--train`` never trains it.

The package follows the study's steps: ``variants`` (what is compared, the paper's numbers),
``options``, ``runs`` (checkpoints; training the missing ones), ``evaluation`` (AP, MC,
reliability, faults from ``faults``' simulated sensor faults, gates), ``statistics``,
``claims``, ``figures`` and ``report`` / ``report_bundled`` (Markdown templates, with
``labels``), all on ``result``, the typed record ``study.json`` holds; ``cli`` runs them in that
order.
"""

from __future__ import annotations

from model_export.study.cli import add_arguments, run

__all__ = ["add_arguments", "run"]
