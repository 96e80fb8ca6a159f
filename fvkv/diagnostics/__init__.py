"""Diagnostics of bounded KV memories: the paper's measures, a per-cache probe and the ``diagnose`` runners.

- :mod:`fvkv.diagnostics.metrics`: directional contrast and its bound, attention entropy and effective
  memory size, dispersion, covering radius, retention timelines (pure torch, validated inputs);
- :mod:`fvkv.diagnostics.probe`: :class:`PolicyProbe`, which measures one cache frame by frame through
  its public accessors, and :class:`DiagnoseResult`;
- :mod:`fvkv.diagnostics.runners`: :func:`diagnose_simulated`, :func:`diagnose_streamvggt` (several
  policies under one budget) and :func:`write_outputs` (CSV, JSON, text, PNG plots);
- :mod:`fvkv.diagnostics.drift`: drift from the unbounded model, no ground truth needed: per policy, layer and
  frame the relative error of the new frame's attention output against full-history attention
  (teacher-forced and free-running; :func:`drift_simulated` on the simulated stream);
- :mod:`fvkv.diagnostics.drift_model`: :func:`drift_streamvggt`, with StreamVGGT's depth, point-map and
  trajectory errors against the unbounded model's;
- :mod:`fvkv.diagnostics.drift_files`: a drift run's CSV, JSON, text and PNGs (:func:`write_drift_outputs`,
  :func:`read_drift_outputs`, :func:`replot_drift`);
- :mod:`fvkv.diagnostics.stand_ins`: StreamVGGT with random weights and a synthetic camera sweep
  (:func:`random_streamvggt`, :func:`synthetic_video`), for runs without a checkpoint or a video.

Every name is importable from ``fvkv.diagnostics`` directly.
"""

from fvkv.diagnostics.drift import (
    DRIFT_POLICIES,
    DriftResult,
    TeacherForcedDrift,
    attention,
    drift_simulated,
    drift_variants,
    relative_error,
)
from fvkv.diagnostics.drift_files import read_drift_outputs, replot_drift, write_drift_outputs
from fvkv.diagnostics.drift_model import depth_relative_error, drift_streamvggt, point_relative_error, trajectory_errors
from fvkv.diagnostics.metrics import (
    attention_entropy,
    contrast_bound,
    contrast_terms,
    covering_radius,
    directional_contrast,
    dispersion,
    effective_memory_size,
    frame_prototypes,
    group_dispersion,
    local_mask,
    mean_direction_energy,
    normalize_keys,
    retention_timeline,
    token_retention,
)
from fvkv.diagnostics.probe import CSV_FIELDS, DiagnoseResult, PolicyProbe, attended_frames, query_index
from fvkv.diagnostics.runners import DEFAULT_POLICIES, diagnose_simulated, diagnose_streamvggt, write_outputs
from fvkv.diagnostics.stand_ins import random_streamvggt, synthetic_video

__all__ = [
    "CSV_FIELDS",
    "DEFAULT_POLICIES",
    "DRIFT_POLICIES",
    "DiagnoseResult",
    "DriftResult",
    "PolicyProbe",
    "TeacherForcedDrift",
    "attended_frames",
    "attention",
    "attention_entropy",
    "contrast_bound",
    "contrast_terms",
    "covering_radius",
    "depth_relative_error",
    "diagnose_simulated",
    "diagnose_streamvggt",
    "directional_contrast",
    "dispersion",
    "drift_simulated",
    "drift_streamvggt",
    "drift_variants",
    "effective_memory_size",
    "frame_prototypes",
    "group_dispersion",
    "local_mask",
    "mean_direction_energy",
    "normalize_keys",
    "point_relative_error",
    "query_index",
    "random_streamvggt",
    "read_drift_outputs",
    "relative_error",
    "replot_drift",
    "retention_timeline",
    "synthetic_video",
    "token_retention",
    "trajectory_errors",
    "write_drift_outputs",
    "write_outputs",
]
