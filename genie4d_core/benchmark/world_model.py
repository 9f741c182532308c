"""``genie4d eval all`` stage of the world model: its metrics on the suite's held-out seeds, as a table."""
from __future__ import annotations

from pathlib import Path

from genie4d_core.benchmark.table import Table
from genie4d_core.worldmodel.evaluate import DEFAULT_CHECKPOINT, EvalConfig, evaluate_world_model_source, table_rows


def evaluate_world_model(ctx):
    """Suite stage ``world_model``: the metrics on the suite's held-out seeds (``ctx.seeds``; object points of the
    tum-dynamic worlds, 60 s each) with the shipped checkpoint; figure ``world_model.png`` beside the report."""
    title = "World model (latent actions, rollout error)"
    if not DEFAULT_CHECKPOINT.is_file():
        return Table("world_model", title, status="not_available", reason=f"no checkpoint at {DEFAULT_CHECKPOINT}")
    seeds = tuple(s for s in ctx.seeds if s >= 1000) or EvalConfig().seeds
    png = "world_model.png"
    res = evaluate_world_model_source("tum-dynamic", seeds, out_png=Path(ctx.out_dir) / png)
    d = res["details"]
    return Table("world_model", title, ["metric", "value", "baseline", "target", "met"], table_rows(res),
                 formats={"value": ".4f", "baseline": ".4f"}, figures=[png],
                 meta={"machine": ctx.machine, "data": d["data"] + " (ground-truth 4D points, not the perception "
                                                                   "stage's)",
                       "alignment": "none (object points in the world frame, relative to the centroid at t)",
                       "command": ctx.command,
                       "notes": (f"checkpoint {Path(d['checkpoint']).name}, step {d['step_s']} s; {d['n_windows']} "
                                 f"windows; codes used = codes given to {d['codes_used_threshold']}; purity/NMI "
                                 f"over {d['n_pure_pairs']} step intervals inside one action span; latent errors = "
                                 "mean squared error per latent dimension, rolled out under the codes inferred from "
                                 "the true states; decoded errors = symmetric Chamfer [m]")})
