"""fv exporter: torch -> ONNX graphs and bundles (see DESIGN §3, §4)."""
