"""Every benchmark of the project, each a ``python -m`` command that prints a table and writes JSON.

* ``speed``: the matcher network, the front-ends and one localization query (``make benchmark``);
  ``--scale`` runs ``scale``;
* ``scale``: the stages on synthetic InLoc databases of N cutouts, on 1 and 2 Dask workers;
* ``ransac``: the hybrid point+line RANSAC against PoseLib's PnPL RANSAC on synthetic queries.

The synthetic inputs they share with the tests are in :mod:`gluestick_loc.datasets.synthetic_inputs`.
"""
