"""Environments for learning: a PettingZoo ``ParallelEnv`` (:mod:`.pettingzoo_env`) and Gymnasium
views (:mod:`.vector_env`) over one lifelong batch episode with the channel inside (:mod:`.core`)."""
