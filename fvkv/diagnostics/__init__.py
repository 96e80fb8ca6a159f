"""Diagnostics of bounded KV memories: the paper's measures, a per-cache probe and the ``diagnose`` runners.

- :mod:`fvkv.diagnostics.metrics`: directional contrast and its bound, attention entropy and effective
  memory size, dispersion, covering radius, retention timelines (pure torch, validated inputs);
- :mod:`fvkv.diagnostics.probe`: :class:`PolicyProbe`, which measures one cache frame by frame through
  its public accessors, and :class:`DiagnoseResult`;
- :mod:`fvkv.diagnostics.runners`: :func:`diagnose_simulated`, :func:`diagnose_streamvggt` (several
  policies under one budget) and :func:`write_outputs` (CSV, JSON, text, PNG plots);
- :mod:`fvkv.diagnostics.drift`: drift from the unbounded model, no ground truth needed: per policy, layer and
  frame the relative error of the new frame's attention output against full-history attention
  (teacher-forced and free-running), and StreamVGGT's depth, point-map and trajectory errors against the
  unbounded model's (:func:`drift_simulated`, :func:`drift_streamvggt`, :func:`write_drift_outputs`).

Every name is importable from ``fvkv.diagnostics`` directly.
"""

from fvkv.diagnostics.drift import (
    DRIFT_POLICIES,
    DriftResult,
    TeacherForcedDrift,
    attention,
    depth_relative_error,
    drift_simulated,
    drift_streamvggt,
    drift_variants,
    point_relative_error,
    random_streamvggt,
    relative_error,
    synthetic_video,
    trajectory_errors,
    write_drift_outputs,
)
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
    "relative_error",
    "retention_timeline",
    "synthetic_video",
    "token_retention",
    "trajectory_errors",
    "write_drift_outputs",
    "write_outputs",
]
