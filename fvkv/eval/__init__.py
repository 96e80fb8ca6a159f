"""Evaluation protocol of the FrameVGGT paper: metrics, dataset readers and runners.

Metrics: :mod:`fvkv.eval.pose` (Umeyama, pose decoding, ATE, RPE), :mod:`fvkv.eval.recon` (Acc, Comp,
NC, alignment, crop, Long3D), :mod:`fvkv.eval.depth` (Abs Rel, delta < 1.25). Readers:
:mod:`~fvkv.eval.sevenscenes`, :mod:`~fvkv.eval.nrgbd`, :mod:`~fvkv.eval.bonn`, :mod:`~fvkv.eval.tum`
(registry in :mod:`~fvkv.eval.datasets`), image conventions in :mod:`~fvkv.eval.images`. Runners:
:mod:`~fvkv.eval.runner` (with :mod:`~fvkv.eval.tasks` and :mod:`~fvkv.eval.tables`); they take any
*predictor* and import no model adapter. The ``fvkv eval`` command (:mod:`fvkv.cli.eval`) builds the
StreamVGGT one. ``docs/eval.md`` summarises the protocol.

Nothing is imported here: each module is imported on use, and open3d / opencv (the ``fvkv[eval]``
extra) only inside the functions that need them.
"""
