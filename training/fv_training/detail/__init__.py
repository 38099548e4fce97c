"""The detail model (paper §4.2): the conditional StyleGAN generators ``G_detail`` and ``G_exp``.

- :mod:`.data`: their training data (UV maps of base fits and of the detailed faces they should
  become) and :mod:`.dataset`: batches in the networks' units;
- the networks live in the exporter, which traces them (:mod:`fv_export.detail_networks` over
  :mod:`fv_export.detail_layers`): mapping network, modulated convolutions with noise inputs, the
  condition encoder whose features are added into the synthesis network, discriminators;
- :mod:`.losses`: the paper's reconstruction terms, non-saturating GAN losses, R1, path length;
- :mod:`.config` and :mod:`.train`: the training loop (EMA, lazy regularisation, resumable
  checkpoints, sample grids, data-parallel processes under torchrun); a run's ``generator.pt``
  goes into a bundle with ``fv-export detail`` (:mod:`fv_export.detail_bundle`).
"""
