"""`lerobot-sodp-train`: `lerobot-train` with SODP's in-memory pre-training data path.

Takes exactly lerobot-train's flags and presets (`--config_path=policies/...json`, `--resume=true`, ...)
and runs LeRobot's own training script; only the dataset (FastLeRobotDataset, batched gathers from whole
columns) and the sampler (the same order, vectorised) differ, see `lerobot_sodp.data.loading.training`.
Datasets with camera or language features train through LeRobotDataset unchanged. Under accelerate:
`accelerate launch -m lerobot_sodp.scripts.train ...`.
"""

from lerobot_sodp.data.loading.training import fast_pretrain_data


def main() -> None:
    from lerobot.scripts import lerobot_train

    with fast_pretrain_data():
        lerobot_train.main()


if __name__ == "__main__":
    main()
