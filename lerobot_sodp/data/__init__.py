"""Data for SODP's pre-training, in four jobs, one subpackage each.

`sources` reads replay buffers and rollouts in other projects' layouts (MTDiff, flat npz, SB3, DP3 zarr),
checks them and picks episodes, for `lerobot-sodp-convert`; `writing` turns whole episodes into a
LeRobotDataset v3 on disk or on the Hub, for both CLIs; `collection` makes new episodes in our envs (a
behaviour's rollouts, or SAC keeping its replay buffer), for `lerobot-sodp-collect`; `loading` serves a
LeRobotDataset to pre-training from whole columns, a batch per gather, for `lerobot-sodp-train` and the
fine-tuner's `reg=pretrain`.
"""
