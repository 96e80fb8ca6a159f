"""Evaluation protocol of the FrameVGGT paper: metrics, dataset readers and runners."""
