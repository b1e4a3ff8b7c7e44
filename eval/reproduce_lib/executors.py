"""Where steps run: local subprocesses (the default) or tasks on a Ray cluster (`--executor=ray`).

The scheduler in `steps.run_steps` decides what starts when; an executor only starts one step's command with
its log file, says whether it finished (and its exit code), and stops it. On Ray every step is a task that
asks for the step's cores (and GPUs) and runs the same command in a subprocess on whichever node has them,
so the repository and the work folder must be on a path every node sees (a shared filesystem, or one
machine).
"""

from __future__ import annotations

import os
import subprocess
import sys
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


def _run_step(cmd: list[str], env: dict[str, str], cwd: str | None, log_path: str) -> int:
    """The body of one Ray task: run the command, stop it when the task is cancelled."""
    with open(log_path, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, **env}, cwd=cwd)
        try:
            return proc.wait()
        except BaseException:  # ray.cancel raises KeyboardInterrupt in the task: the command must end too
            _terminate(proc)
            raise


class RayExecutor:
    """Steps as Ray tasks with `num_cpus` = the step's cores and `num_gpus` = its GPUs. `address` is passed to
    `ray.init` ('auto' joins the cluster this machine is part of; None starts a local instance of
    `num_cpus` cores)."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise SystemExit(
                "eval.reproduce: --executor=ray needs Ray: pip install -e '.[ray]' (or pip install ray)"
            ) from None
        self.ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs = {"address": address} if address else {"num_cpus": num_cpus}
            for attempt in range(3):
                try:
                    ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
                    break
                except Exception as e:  # Ray gives its raylet a fixed 30 s to start: a busy machine misses it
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
        task = self._task.options(num_cpus=cpus, num_gpus=gpus, max_retries=0)
        return task.remote(cmd, env, str(cwd) if cwd else None, str(log_path)), log_path

    def poll(self, handle: Any) -> int | None:
        ref, log_path = handle
        ready, _ = self.ray.wait([ref], timeout=0)
        if not ready:
            return None
        try:
            return int(self.ray.get(ref))
        except Exception as e:  # the task itself failed (worker lost, cancelled): the step failed, say why
            with open(log_path, "a") as fh:
                fh.write(f"\n[ray] the task failed: {e}\n")
            return 1

    def stop(self, handle: Any) -> None:
        ref, _ = handle
        self.ray.cancel(ref)
        ready, _ = self.ray.wait([ref], timeout=60)
        if not ready:
            self.ray.cancel(ref, force=True)

    def describe(self, handle: Any) -> str:
        return f"ray task {handle[0].task_id().hex()[:12]}"

    def close(self) -> None:
        if self._owns:
            self.ray.shutdown()


def make_executor(kind: str, address: str | None = None, num_cpus: int | None = None):
    if kind == "local":
        return LocalExecutor()
    if kind == "ray":
        return RayExecutor(address, num_cpus)
    raise SystemExit(f"eval.reproduce: --executor must be local or ray, got {kind!r}")
