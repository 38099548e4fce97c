"""Evaluation: the reconstruction error of docs/design.md §7 (:mod:`.face_metric`), fitting base
models to scans (:mod:`.scan_fitting`, :mod:`.scan_eval`), and the torch reference fitter
(:mod:`.reference_fit`)."""
