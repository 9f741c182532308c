"""Fine-tune the shipped adapter checkpoint without track labels (lambda_track 0): reconstruction regression +
pose-only reprojection, with or without the semantic-consistency loss.

    .venv/bin/python docs/experiments/semantic4d_semloss_without_tracks/fine_tune.py LAMBDA_SEM OUT_DIR
"""
import sys
from dataclasses import replace

from genie4d_core.semantic4d.train import preset_config, train


def main(lambda_sem: float, out: str) -> None:
    cfg = preset_config("default", "adapter_semloss" if lambda_sem > 0 else "adapter", steps=2000, lr=1e-4,
                        lr_schedule="cosine", lr_final_scale=0.1, seed=0)
    cfg = replace(cfg, loss=replace(cfg.loss, lambda_track=0.0, lambda_reproj=1.0, lambda_sem=lambda_sem))
    print(cfg.loss)
    print(train(cfg, out, init_from="genie4d_core/semantic4d/checkpoints/adapter.pt", progress=False).checkpoint)


if __name__ == "__main__":
    main(float(sys.argv[1]), sys.argv[2])
