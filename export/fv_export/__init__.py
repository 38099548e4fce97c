"""fv exporter: torch -> ONNX graphs and bundles (see docs/design.md §3, §4)."""
