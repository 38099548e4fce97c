"""The landmark refiner: its training data from synthetic photos (:mod:`.refiner_data`) and its
training (:mod:`.landmark_refiner`); the network and its export live in
:mod:`fv_export.refiner_graph`."""
