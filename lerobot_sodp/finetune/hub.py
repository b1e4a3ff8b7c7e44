"""Pushing a fine-tuned checkpoint to the Hub the way lerobot-train does: the policy files, its processors,
the run's config and a model card, in one commit."""

from __future__ import annotations

import shutil
from pathlib import Path

# What LeRobot's `push_model_to_hub` uploads (lerobot/policies/pretrained.py).
ALLOW_PATTERNS = ["*.safetensors", "*.json", "*.yaml", "*.md"]
REQUIRED_FILES = ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")


def model_card(
    repo_id: str, base_model: str | None, env_type: str, task: str, metrics: dict | None, policy_type: str
) -> str:
    """The card of a fine-tuned `policy_type` checkpoint (its config.json `type`: sodp, diffusion)."""
    from huggingface_hub import ModelCard, ModelCardData

    data = ModelCardData(
        library_name="lerobot",
        license="apache-2.0",
        pipeline_tag="robotics",
        tags=list(
            dict.fromkeys(["lerobot", policy_type, "diffusion-policy", "reinforcement-learning", "robotics"])
        ),
        base_model=base_model if base_model and "/" in base_model and not Path(base_model).exists() else None,
    )
    lines = [
        "---",
        data.to_yaml(),
        "---",
        f"# {repo_id}",
        "",
        f"A LeRobot `{policy_type}` policy fine-tuned on `{env_type}` task `{task}` with "
        "`lerobot-sodp-finetune` (SODP's PPO",
        "over the denoising chain with BC regularisation on the agent's own successful chunks).",
        "",
        f"Base model: `{base_model}`." if base_model else "",
        "",
        "Evaluate it with:",
        "",
        "```bash",
        f"lerobot-eval --policy.path={repo_id} --env.type={env_type} --env.task={task}",
        "```",
    ]
    if metrics:
        lines += ["", "Last logged metrics:", ""] + [f"- {k}: {v}" for k, v in metrics.items() if v != ""]
    return ModelCard("\n".join(lines) + "\n").content


def stage_push_folder(pretrained_dir: Path, dest: Path, card: str) -> Path:
    """Copy what would be uploaded into `dest` (the policy folder's files matching LeRobot's patterns +
    README)."""
    pretrained_dir, dest = Path(pretrained_dir), Path(dest)
    missing = [f for f in REQUIRED_FILES if not (pretrained_dir / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{pretrained_dir} lacks {missing}: not a complete policy folder")
    dest.mkdir(parents=True, exist_ok=True)
    for f in pretrained_dir.iterdir():
        if f.is_file() and any(f.match(p) for p in ALLOW_PATTERNS):
            shutil.copy2(f, dest / f.name)
    (dest / "README.md").write_text(card)
    return dest


def push_folder(folder: Path, repo_id: str, private: bool = False) -> str:
    from huggingface_hub import HfApi

    api = HfApi()
    repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
    info = api.upload_folder(
        repo_id=repo_id,
        repo_type="model",
        folder_path=str(folder),
        commit_message="Upload fine-tuned policy, processors, config and model card",
        allow_patterns=ALLOW_PATTERNS,
        ignore_patterns=["*.tmp", "*.log"],
    )
    return info.repo_url.url
