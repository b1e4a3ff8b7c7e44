"""Make `accelerate launch --cpu --num_processes=N` start N fine-tune processes.

accelerate 1.x sends `--cpu` to its one-process launcher (several CPU processes need MPI there): it sets
MASTER_ADDR/MASTER_PORT for the processes it never starts and runs the script once. The fine-tuner notices
that launch, reads N from accelerate's own command line (parsed with accelerate's own parser) and replaces
itself with `torch.distributed.run` over the same program and flags: N processes on the CPU, gloo.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Mapping

import psutil


def _is_true(value: str | None) -> bool:
    return (value or "").lower() in ("1", "true", "yes")


def accelerate_launch_args(cmdline: list[str]) -> list[str] | None:
    """The arguments after `launch` when `cmdline` is an `accelerate launch` (or `accelerate-launch`)
    command."""
    for i, token in enumerate(cmdline):
        name = os.path.basename(token)
        if name == "accelerate" and i + 1 < len(cmdline) and cmdline[i + 1] == "launch":
            return cmdline[i + 2 :]
        if name == "accelerate-launch" or token == "accelerate.commands.launch":
            return cmdline[i + 1 :]
    return None


def requested_processes(launch_args: list[str]) -> int | None:
    """--num_processes of an `accelerate launch` argument list, parsed by accelerate's parser."""
    from accelerate.commands.launch import launch_command_parser

    try:
        with contextlib.redirect_stderr(io.StringIO()):  # argparse's usage text is not ours to print
            args = launch_command_parser().parse_args(launch_args)
    except SystemExit:  # not a command line accelerate itself would accept
        return None
    return args.num_processes if args.cpu else None


def started_by_cpu_launcher(environ: Mapping[str, str]) -> bool:
    """accelerate's one-process `--cpu` launcher started this process and nothing has made it one of
    several (it sets MASTER_ADDR only when more processes were asked for; torchrun sets WORLD_SIZE)."""
    return (
        _is_true(environ.get("ACCELERATE_USE_CPU"))
        and "MASTER_ADDR" in environ
        and "WORLD_SIZE" not in environ
    )


def cpu_launch_processes(environ: Mapping[str, str], parent_cmdline: list[str]) -> int | None:
    """N when this process is the single one that `accelerate launch --cpu --num_processes=N>1` started."""
    if not started_by_cpu_launcher(environ):
        return None
    launch_args = accelerate_launch_args(parent_cmdline)
    n = requested_processes(launch_args) if launch_args is not None else None
    return n if n is not None and n > 1 else None


def torchrun_command(n: int, environ: Mapping[str, str], orig_argv: list[str]) -> list[str] | None:
    """`python -m torch.distributed.run --nproc_per_node=n ...` re-running this program with its flags;
    None for a program accelerate's launcher does not write (`python -m module ...`, `python script`)."""
    if len(orig_argv) < 2:
        return None
    if orig_argv[1] == "-m":
        if len(orig_argv) < 3:
            return None
        program = ["-m", orig_argv[2], *orig_argv[3:]]
    elif orig_argv[1].startswith("-"):
        return None
    else:
        program = orig_argv[1:]
    return [
        sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={n}", "--nnodes=1",
        f"--master_addr={environ['MASTER_ADDR']}", f"--master_port={environ.get('MASTER_PORT', '29500')}",
        *program,
    ]  # fmt: skip


def relaunch_cpu_processes() -> str | None:
    """Exec N processes in place of this one after `accelerate launch --cpu --num_processes=N`.

    Returns (without exec) a warning when the launch asked for N > 1 CPU processes and cannot be widened;
    None when there is nothing to do.
    """
    if not started_by_cpu_launcher(os.environ):  # the common case: no parent to inspect
        return None
    try:
        parent = psutil.Process().parent()
        parent_cmdline = parent.cmdline() if parent is not None else []
    except psutil.Error:
        parent_cmdline = []
    n = cpu_launch_processes(os.environ, parent_cmdline)
    if n is None:
        return None
    cmd = torchrun_command(n, os.environ, list(sys.orig_argv))
    if cmd is None:
        return (
            f"accelerate launch --cpu asked for {n} processes but this program's command line "
            f"{sys.orig_argv} cannot be re-run by torch.distributed.run: ONE process runs. Use "
            f"`torchrun --nproc_per_node={n} -m lerobot_sodp.scripts.finetune ...`."
        )
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(cmd[0], cmd)  # same PID: accelerate waits for, and signals, the torchrun that replaces us
    return None  # unreachable


def single_process_cpu_launch_warning(world_size: int) -> str | None:
    """The warning for an `accelerate launch --cpu --num_processes>1` that still runs one process
    (accelerate sets MASTER_ADDR for the processes it never starts): `relaunch_cpu_processes` could not
    widen it."""
    if world_size == 1 and started_by_cpu_launcher(os.environ):
        return (
            "accelerate launch --cpu started ONE process (accelerate's --cpu launcher does not start "
            "several without MPI, and it could not be re-run here as several). For N processes on CPU run "
            "`torchrun --nproc_per_node=N -m lerobot_sodp.scripts.finetune ...` or `accelerate launch "
            "--multi_gpu --num_processes=N -m lerobot_sodp.scripts.finetune ...`; without GPUs they run "
            "on the CPU."
        )
    return None
