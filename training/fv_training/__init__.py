"""fv training (PyTorch): the base models (:mod:`.models`), the synthetic hybrid dataset
(:mod:`.synth`), registration (:mod:`.registration`), evaluation (:mod:`.evaluation`), the landmark
refiner (:mod:`.refiner`), and the ``fv-train`` command line (:mod:`.cli`)."""
