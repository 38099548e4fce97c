"""Registration of the hybrid dataset and of user scans to the template topology (paper §3):
the pipeline (:mod:`.pipeline`: landmarks, rigid alignment, base-model fit, non-rigid ICP,
up-sampling, datasets and user scans), non-rigid ICP (:mod:`.nonrigid_icp`) on a deformation
graph (:mod:`.deformation_graph`), and the UV-space up-sampling (:mod:`.uv_upsampling`)."""
