"""How the fine-tuner widens `accelerate launch --cpu --num_processes=N` to N processes (the end-to-end run is
tests/test_finetune_cli.py::test_two_processes_each_with_their_own_envs)."""

import sys

from lerobot_sodp.finetune.launch import (
    accelerate_launch_args,
    cpu_launch_processes,
    requested_processes,
    single_process_cpu_launch_warning,
    torchrun_command,
)

PARENT = [
    "/venv/bin/python", "/venv/bin/accelerate", "launch", "--cpu", "--num_processes=2",
    "--main_process_port=29700", "-m", "lerobot_sodp.scripts.finetune", "--env.type=metaworld_state",
]  # fmt: skip
CPU_LAUNCH_ENV = {"ACCELERATE_USE_CPU": "True", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29700"}


def test_launch_args_are_found_in_each_form_of_the_accelerate_command():
    assert accelerate_launch_args(PARENT) == PARENT[3:]
    assert accelerate_launch_args(["accelerate-launch", "--cpu", "x.py"]) == ["--cpu", "x.py"]
    assert accelerate_launch_args(["python", "-m", "accelerate.commands.launch", "--cpu", "x.py"]) == [
        "--cpu",
        "x.py",
    ]
    assert accelerate_launch_args(["bash", "-c", "lerobot-sodp-finetune"]) is None


def test_requested_processes_reads_accelerates_own_flags():
    assert requested_processes(PARENT[3:]) == 2
    assert requested_processes(["--cpu", "--num_processes", "3", "train.py", "--num_processes=9"]) == 3
    assert requested_processes(["--cpu", "train.py"]) is None  # accelerate's default: one process
    assert requested_processes(["--multi_gpu", "--num_processes=2", "train.py"]) is None  # not the --cpu path
    assert requested_processes(["--no-such-flag"]) is None


def test_only_the_single_process_of_a_cpu_launch_is_widened():
    assert cpu_launch_processes(CPU_LAUNCH_ENV, PARENT) == 2
    # already one of N processes (torchrun / --multi_gpu set WORLD_SIZE): nothing to do
    assert cpu_launch_processes({**CPU_LAUNCH_ENV, "WORLD_SIZE": "2"}, PARENT) is None
    # not started by accelerate's CPU launcher
    assert cpu_launch_processes({"MASTER_ADDR": "127.0.0.1"}, PARENT) is None
    single = [a for a in PARENT if a != "--num_processes=2"]
    assert cpu_launch_processes(CPU_LAUNCH_ENV, single) is None


def test_torchrun_command_reruns_the_same_program_and_flags():
    cmd = torchrun_command(2, CPU_LAUNCH_ENV, ["/venv/bin/python", "-m", "pkg.mod", "--a=1", "--b"])
    assert cmd[:3] == [sys.executable, "-m", "torch.distributed.run"]
    assert "--nproc_per_node=2" in cmd and "--master_port=29700" in cmd and "--master_addr=127.0.0.1" in cmd
    assert cmd[-4:] == ["-m", "pkg.mod", "--a=1", "--b"]
    script = torchrun_command(3, CPU_LAUNCH_ENV, ["python", "/x/train.py", "--a"])
    assert script[-2:] == ["/x/train.py", "--a"] and "--nproc_per_node=3" in script
    assert torchrun_command(2, CPU_LAUNCH_ENV, ["python", "-c", "print(1)"]) is None


def test_a_launch_that_stays_single_says_how_to_get_several(monkeypatch):
    monkeypatch.setenv("ACCELERATE_USE_CPU", "True")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    warning = single_process_cpu_launch_warning(1)
    assert "started ONE process" in warning and "torchrun --nproc_per_node=N" in warning
    assert single_process_cpu_launch_warning(2) is None
