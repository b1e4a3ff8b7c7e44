"""Does the fine-tuner's final evaluation agree with lerobot-eval on the same checkpoint?

    .venv/bin/python -m eval.eval_agreement --work=eval/results/cpu-small/work
    .venv/bin/python -m eval.eval_agreement --work=eval/results/cpu-small   # the committed ledger
    .venv/bin/python -m eval.eval_agreement --work=eval/results/diffusion_reach_full   # a sweep's ledger

For every finished fine-tune step of a reproduction's or a sweep's work folder (`python -m eval.reproduce`,
`python -m eval.finetune_sweep`), or of its committed ledger (which keeps the same metrics.csv and
lerobot-eval's summary), that has a finished lerobot-eval of its checkpoint: the last in-loop evaluation
(metrics.csv's `eval_success_rate` over `eval_episodes`) against lerobot-eval's `pc_success`, their
difference, and whether it is within 2 standard errors of a difference of two binomial rates
(sqrt(p(1-p)/n_a + p(1-p)/n_b) at their pooled p). The two use different episode seeds, so agreement means
"the same policy quality within sampling noise", not equal numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from eval.reproduce_lib.plan import eval_info_path
from lerobot_sodp.finetune.metrics import read_metrics


def pairs(work: Path) -> list[dict]:
    out = []
    for run in sorted((work / "steps").glob("ft_*")):
        metrics = run / "out" / "metrics.csv"
        if not (run / "done.json").exists() or not metrics.exists():
            continue
        evaluated = [r for r in read_metrics(metrics) if r.get("eval_success_rate") not in (None, "")]
        if not evaluated or not evaluated[-1].get("eval_episodes"):
            continue
        # a reproduction names an evaluation eval_<run>__<task>, a sweep (eval/finetune_sweep.py) eval_<run>
        sweep_eval = work / "steps" / f"eval_{run.name}"
        scored = [sweep_eval] if sweep_eval.is_dir() else []
        for ev in [*scored, *sorted((work / "steps").glob(f"eval_{run.name}__*"))]:
            info = eval_info_path(ev)
            if not (ev / "done.json").exists() or info is None:
                continue
            groups = json.loads(info.read_text())["per_group"]
            if len(groups) != 1:  # a checkpoint scored on other tasks (forgetting): not the same protocol
                continue
            (group,) = groups.values()
            out.append(
                {
                    "run": run.name,
                    "in_loop": 100 * float(evaluated[-1]["eval_success_rate"]),
                    "in_loop_n": int(float(evaluated[-1]["eval_episodes"])),
                    "lerobot_eval": float(group["pc_success"]),
                    "lerobot_eval_n": int(group["n_episodes"]),
                }
            )
    return out


def within_two_se(p: dict) -> tuple[float, bool]:
    a, b, na, nb = p["in_loop"] / 100, p["lerobot_eval"] / 100, p["in_loop_n"], p["lerobot_eval_n"]
    pooled = (a * na + b * nb) / (na + nb)
    se = math.sqrt(max(pooled * (1 - pooled), 1e-12) * (1 / na + 1 / nb))
    return 100 * 2 * se, abs(a - b) <= 2 * se


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m eval.eval_agreement",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--work",
        type=Path,
        required=True,
        help="a work folder (eval/results/<preset>/work), or eval/results/<preset> for its ledger",
    )
    args = ap.parse_args(argv)
    found = pairs(args.work)
    if not found:
        print(f"no fine-tune run with both evaluations under {args.work}")
        return 1
    print(f"{'run':52s} {'in-loop':>14s} {'lerobot-eval':>14s} {'diff':>6s} {'2 SE':>5s}")
    inside = 0
    for p in found:
        two_se, ok = within_two_se(p)
        inside += ok
        print(
            f"{p['run']:52s} {p['in_loop']:6.1f} of {p['in_loop_n']:3d}  {p['lerobot_eval']:6.1f} of "
            f"{p['lerobot_eval_n']:3d}  {p['in_loop'] - p['lerobot_eval']:+6.1f} {two_se:5.1f}"
        )
    diffs = [p["in_loop"] - p["lerobot_eval"] for p in found]
    mean = sum(diffs) / len(diffs)
    print(
        f"{len(found)} checkpoints: mean difference {mean:+.1f} points, mean |difference| "
        f"{sum(abs(d) for d in diffs) / len(diffs):.1f}; within 2 standard errors: {inside} of {len(found)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
