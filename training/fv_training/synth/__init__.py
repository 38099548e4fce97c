"""The synthetic hybrid dataset (paper §3) and photo renders: procedural albedo
(:mod:`.albedo`), identity variation (:mod:`.identity_variation`), expressions
(:mod:`.expressions`), the RGB-D sensor model (:mod:`.rgbd_sensor`), cloud fusion
(:mod:`.cloud_fusion`) and coarse captures (:mod:`.coarse_capture`), scan detail
(:mod:`.scan_detail`) and detailed scans (:mod:`.detailed_scan`), the resumable dataset format
(:mod:`.hybrid_dataset`), and photo-like renders of faces (:mod:`.synthetic_faces`)."""
