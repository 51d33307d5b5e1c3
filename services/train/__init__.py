"""Training scripts for the learned policies (top floor, behind ``cdc train``): one file per
stage in the CleanRL manner (``bc_local.py``, ``ac_local.py``), a config dataclass at the top and
the loop written out; ``common.py`` holds what the stages share (expert labels, evaluation through
the product's own batch runner, logs and curves)."""
