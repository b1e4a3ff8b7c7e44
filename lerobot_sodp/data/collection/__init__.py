"""Collecting: new episodes recorded in our envs, for `lerobot-sodp-collect`.

`collectors` runs a behaviour (random, scripted, or a LeRobot checkpoint via `policy_behavior`); `sac` trains
SAC (`sac_backends`: sb3 or sbx) and keeps its whole replay buffer, the sub-optimal experience SODP pre-trains
on; `adroit_sac` does the same on Adroit while recording the point clouds SAC's states came with.
"""
