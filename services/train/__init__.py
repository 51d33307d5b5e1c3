"""Training scripts for the learned policies (top floor, behind ``cdc train``): one file per
stage in the CleanRL manner (``bc_local.py``, ``ac_local.py``, ``cloud.py``), a config dataclass at
the top and the loop (config -> rollout -> update -> evaluate) written out; ``rl.py`` holds the
reinforcement-learning pieces they share (rewards, GAE, the PPO loss terms, checkpoint and resume),
``common.py`` the rest (expert labels, evaluation through the product's own batch runner, logs and
curves)."""
