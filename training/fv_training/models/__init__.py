"""The face prior and the base models built on it: the ICT FaceKit prior (:mod:`.ict_prior`),
identity and expression sampling (:mod:`.sampling`), PCA (:mod:`.pca`), the default base model
(:mod:`.base_model`), the paper's base model from registered data (:mod:`.paper_base_model`) and
the MediaPipe landmark embedding of a model (:mod:`.landmark_embedding`)."""
