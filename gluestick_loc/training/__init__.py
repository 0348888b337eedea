"""Training GlueStick (paper Sec. 3.5 and Sec. 4) on the weight-free front-end (RootSIFT + LSD wireframe).

* :mod:`.loss`: the NLL of Eq. 8 over the point and line assignments (dustbins for UNMATCHED,
  IGNORE excluded).
* :mod:`.data`: homography pairs of increasing difficulty from photos and procedural images
  (random crops, photometric augmentation) and RGB-D pairs of the synthetic scenes with GT from
  :mod:`gluestick_loc.gt`; the keys of each kind of pool and their defaults (``POOL_SCHEMAS``), the data checks.
* :mod:`.cache`: the HDF5 feature cache of a pool of pairs.
* :mod:`.conf`: the keys of a training configuration (``TrainingConf``, ``DEFAULT_TRAIN``: config
  kind ``train``) and their checks.
* :mod:`.trainer`: the loop (Adam, clipping, curriculum, validation, atomic checkpoints, resume).
* :mod:`.report`: curves from ``metrics.jsonl`` as numbers and a PNG (drawn by :mod:`gluestick_loc.viz.curves`).

Entry point: ``python -m pipelines.train --config configs/train/homography.yaml``.
"""
