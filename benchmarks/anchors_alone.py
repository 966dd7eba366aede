"""What a checkpoint's anchors give without anything learned: the figure its gain is measured against.

Usage: python benchmarks/anchors_alone.py --checkpoint RUN/checkpoints/best.ckpt --dataset demo-test [--threads 2]

The checkpoint must have anchors (`EMPConfig.cv_anchor_scales` and `cv_anchor_lateral`, e.g. from
`--set fit_cv_anchors=true`). Mode k predicts its anchor, constant velocity x (s_k + i l_k), with equal
scores (emp_model/anchors.anchors_alone), evaluated like `emp eval` on every scenario with a complete focal
future. Prints one JSON object: the scales and lateral factors, the scenario count, and the overall metrics
of the anchors alone and of constant velocity. Called by benchmarks/quality.py on its first model (both
models' anchors come from the same training set).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataset", required=True, help="a normalized store with futures: path or registered name")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    import torch

    from emp_cli.commands.eval import load_for_dataset
    from emp_model.anchors import anchors_alone
    from emp_model.evaluate import evaluate

    if args.threads:
        torch.set_num_threads(args.threads)
    model, config, meta, store, dataset, device = load_for_dataset(Path(args.checkpoint), args.dataset, "cpu")
    result = evaluate(anchors_alone(model), dataset, hz=float(meta["hz"]), device=device)
    print(json.dumps({"scales": list(config.cv_anchor_scales), "lateral": list(config.cv_anchor_lateral),
                      "scenarios": result.scenarios,
                      "anchors_alone": result.model["overall"], "constant_velocity": result.baseline["overall"]},
                     indent=1))


if __name__ == "__main__":
    main()
