"""Cross-process helpers of the fine-tuner: every process runs its own envs, and all of them must take the
same decisions (seed or update, skip a non-finite step, stop) and hold the same weights.

A thin layer over accelerate's process group (gloo on a CPU); with one process every call is local.
"""

from __future__ import annotations

import torch
from torch import Tensor


class Processes:
    def __init__(self, accelerator):
        self.acc = accelerator
        self.rank, self.world = accelerator.process_index, accelerator.num_processes
        self.is_main = accelerator.is_main_process
        self.device = accelerator.device

    def sum(self, value: float) -> float:
        """`value` summed over processes."""
        if self.world == 1:
            return float(value)
        return float(self.acc.reduce(torch.tensor(float(value), device=self.device), reduction="sum").item())

    def mean(self, value: float) -> float:
        """`value` averaged over processes (a decision every process then takes alike)."""
        return self.sum(value) / self.world

    def all_finite(self, loss: Tensor) -> bool:
        """True only when the loss is finite on every process (so all of them skip the step together)."""
        finite = torch.tensor(float(torch.isfinite(loss.detach()).all()), device=self.device)
        if self.world > 1:
            finite = self.acc.reduce(finite, reduction="mean")
        return finite.item() >= 1.0

    def average_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """Replace each gradient by its mean over processes (a missing gradient counts as zeros)."""
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        if self.world == 1:
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            return
        flat = self.acc.reduce(torch.cat([g.flatten() for g in grads]), reduction="mean")
        offset = 0
        for p, g in zip(params, grads, strict=True):
            p.grad = flat[offset : offset + g.numel()].view_as(g).clone()
            offset += g.numel()

    def check_weights_agree(self, params: list[torch.nn.Parameter], when: str) -> bool:
        """Every step applies the same averaged gradient everywhere, so all processes hold the same weights
        and rank 0's checkpoint stands for all of them; a mismatch raises instead of being saved. Returns
        whether a check ran (more than one process)."""
        if self.world == 1:
            return False
        with torch.no_grad():
            digest = torch.stack(
                [sum(p.double().sum() for p in params), sum(p.double().abs().sum() for p in params)]
            )
        digests = self.acc.gather(digest.to(self.device).unsqueeze(0))  # (world, 2)
        if not bool((digests == digests[0]).all()):
            raise RuntimeError(
                f"the {self.world} processes' weights differ {when} (sum, sum|w| per process: "
                f"{digests.tolist()}); their gradients were not averaged alike"
            )
        return True

    def gather_objects(self, obj) -> list:
        """[obj of rank 0, obj of rank 1, ...] on every process."""
        if self.world == 1:
            return [obj]
        from accelerate.utils import gather_object

        return gather_object([obj])

    def barrier(self) -> None:
        self.acc.wait_for_everyone()
