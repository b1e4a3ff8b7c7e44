"""Where steps run: local subprocesses (the default) or tasks on a Ray cluster (`--executor=ray`).

The scheduler in `steps.run_steps` decides what starts when; an executor only starts one step's command with
its log file, says whether it finished (and its exit code), and stops it. On Ray every step is a task that
asks for the step's cores (and GPUs) and runs the same command in a subprocess on whichever node has them,
so the repository and the work folder must be on a path every node sees (a shared filesystem, or one
machine).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _terminate(proc: subprocess.Popen) -> None:
    """SIGTERM, a minute to stop (the CLIs clean up their staging folders), then SIGKILL."""
    proc.terminate()
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class LocalExecutor:
    """Each step is a child process of this one, writing into its log file."""

    name = "local"

    def start(self, cmd: list[str], env: dict[str, str], cwd: Path | None, log_path: Path, cpus: int,
              gpus: float) -> Any:  # fmt: skip
        fh = open(log_path, "w")  # noqa: SIM115 (closed when the process ends)
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, **env}, cwd=cwd)
        return proc, fh

    def poll(self, handle: Any) -> int | None:
        proc, fh = handle
        code = proc.poll()
        if code is not None:
            fh.close()
        return code

    def stop(self, handle: Any) -> None:
        proc, fh = handle
        _terminate(proc)
        fh.close()

    def describe(self, handle: Any) -> str:
        return f"pid {handle[0].pid}"

    def close(self) -> None:
        pass


ATTEMPT = ".ray_attempt.json"  # in the step folder: the process group of the attempt running there


def _end_attempt(folder: Path) -> None:
    """SIGKILL the process group of an attempt whose Ray worker is gone (a killed worker orphans its
    command, which would go on writing into the folder), and wait until its leader has exited; nothing
    when no attempt is recorded there."""
    try:
        pgid = json.loads((folder / ATTEMPT).read_text())["pgid"]
    except (OSError, ValueError, KeyError):
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)
    deadline = time.monotonic() + 60
    while _running(pgid) and time.monotonic() < deadline:
        time.sleep(0.05)
    (folder / ATTEMPT).unlink(missing_ok=True)


def _running(pid: int) -> bool:
    """Whether `pid` exists and is not a zombie (a killed orphan stays one until its new parent reaps it)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def recorded(cmd: list[str], attempt: Path) -> list[str]:
    """`cmd` behind a shell that first records its own process group in `attempt`, then becomes `cmd`
    (exec: the same pid). The child writes the record itself, before the command starts, so a worker killed
    at any moment after the fork still leaves its command findable by the next attempt."""
    script = 'printf \'{"pgid": %d}\' $$ > "$0.tmp" && mv "$0.tmp" "$0" && exec "$@"'
    return ["/bin/sh", "-c", script, str(attempt), *cmd]


def _run_step(cmd: list[str], env: dict[str, str], cwd: str | None, log_path: str, fresh: list[str]) -> int:
    """The body of one Ray task (run again by Ray when its worker dies): end what an earlier attempt left
    running, remove what it wrote (everything in the step folder but `fresh`, the files there before the
    first attempt), run the command in its own process group, and stop it when the task is cancelled."""
    folder = Path(log_path).parent
    _end_attempt(folder)
    for item in folder.iterdir():  # nothing on a first attempt
        if item.name not in fresh:
            shutil.rmtree(item) if item.is_dir() and not item.is_symlink() else item.unlink()
    with open(log_path, "w") as fh:
        proc = subprocess.Popen(recorded(cmd, folder / ATTEMPT), stdout=fh, stderr=subprocess.STDOUT,
                                env={**os.environ, **env}, cwd=cwd, start_new_session=True)  # fmt: skip
        try:
            code = proc.wait()
        except BaseException:  # ray.cancel raises KeyboardInterrupt in the task: the command must end too
            _terminate(proc)
            raise
    (folder / ATTEMPT).unlink(missing_ok=True)
    return code


class RayExecutor:
    """Steps as Ray tasks with `num_cpus` = the step's cores and `num_gpus` = its GPUs. `address` is passed to
    `ray.init` ('auto' joins the cluster this machine is part of; None starts a local instance of
    `num_cpus` cores, in a temporary folder of its own). A step whose worker dies (killed, out of memory, a
    lost node) is run again from a clean step folder, up to `max_retries` times; a command that exits
    non-zero is a failed step, not retried."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = 3):
        try:
            import ray
        except ImportError:
            raise SystemExit(
                "eval.reproduce: --executor=ray needs Ray: pip install -e '.[ray]' (or pip install ray)"
            ) from None
        self.ray = ray
        self.max_retries = max_retries
        self._owns = not ray.is_initialized()
        self._temp_dir = None
        if self._owns:
            if address:
                kwargs = {"address": address}
            else:
                # "local": never join a cluster found through RAY_ADDRESS or /tmp/ray; an own short
                # folder (Ray's socket paths must stay short): no session, socket or lock is shared with
                # another local instance on this machine
                self._temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
                kwargs = {"address": "local", "num_cpus": num_cpus, "_temp_dir": self._temp_dir}
            for attempt in range(3):
                try:
                    ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
                    break
                except Exception as e:
                    # Ray's own bound on its raylet's start is a constant of ray/_private/node.py
                    # (raylet_start_wait_time_s), which a loaded machine can pass: start again
                    if "timed out during startup" not in str(e) or attempt == 2:
                        raise
                    ray.shutdown()
        # this module is not importable on the workers (eval/ is not installed): ship the task body by value
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        self._task = ray.remote(_run_step)

    def cluster_cpus(self) -> int:
        return int(self.ray.cluster_resources().get("CPU", 1))

    def start(self, cmd: list[str], env: dict[str, str], cwd: Path | None, log_path: Path, cpus: int,
              gpus: float) -> Any:  # fmt: skip
        task = self._task.options(num_cpus=cpus, num_gpus=gpus, max_retries=self.max_retries,
                                  retry_exceptions=False)  # fmt: skip
        fresh = sorted(p.name for p in Path(log_path).parent.iterdir())  # cmd.txt and what `prepare` wrote
        return task.remote(cmd, env, str(cwd) if cwd else None, str(log_path), fresh), log_path

    def poll(self, handle: Any) -> int | None:
        ref, log_path = handle
        ready, _ = self.ray.wait([ref], timeout=0)
        if not ready:
            return None
        try:
            return int(self.ray.get(ref))
        except Exception as e:  # the task itself failed (worker lost, cancelled): the step failed, say why
            _end_attempt(Path(log_path).parent)  # its last worker is gone, maybe not its command
            with open(log_path, "a") as fh:
                fh.write(f"\n[ray] the task failed: {e}\n")
            return 1

    def stop(self, handle: Any) -> None:
        ref, log_path = handle
        self.ray.cancel(ref)
        ready, _ = self.ray.wait([ref], timeout=60)
        if not ready:
            self.ray.cancel(ref, force=True)  # kills the worker, not the command's own process group
            _end_attempt(Path(log_path).parent)

    def describe(self, handle: Any) -> str:
        return f"ray task {handle[0].task_id().hex()[:12]}"

    def close(self) -> None:
        if self._owns:
            self.ray.shutdown()
        if self._temp_dir is not None:
            shutil.rmtree(self._temp_dir, ignore_errors=True)


def make_executor(kind: str, address: str | None = None, num_cpus: int | None = None):
    if kind == "local":
        return LocalExecutor()
    if kind == "ray":
        return RayExecutor(address, num_cpus)
    raise SystemExit(f"eval.reproduce: --executor must be local or ray, got {kind!r}")
