"""The dataset pipelines: ``python -m gluestick_loc.pipelines.sevenscenes`` (``inloc``, ``run``,
``matching_eval``, ``train``, ``demo``, ``hloc_7scenes``). In a checkout, ``python -m
pipelines.<name>`` runs the same module (the top-level ``pipelines`` folder, not installed)."""
