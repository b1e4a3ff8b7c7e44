"""Loading for pre-training: LeRobotDatasets served at the speed of the planner's update.

`columns` decodes the parquet columns once into whole tensors (in RAM, or memory-mapped from a cache);
`dataset` is FastLeRobotDataset, whose items equal LeRobotDataset's and whose `__getitems__` gathers a whole
batch at once (`collate` lets torch's default collate pass that batch through); `sampler` is LeRobot's
episode-aware sampler, vectorised; `training` puts both into LeRobot's own training script, for
`lerobot-sodp-train`.
"""
