"""The world model on perception output: a synthetic sequence rendered, run through the semantic-4D runner (the
``semantic4d`` node's library), its newest 4D points fed to :class:`WorldModelRunner` (the ``world_model`` node's
library) every model step, and the inferred latent actions scored against the true actions of the objects they are
associated with. The same runner fed the objects' ground-truth points over the same steps is the reference.

Per step k (every ``step_s`` of scene time; the nearest camera frame):

* perception: ``Semantic4DRunner.process`` on the frame (image, ground-truth camera pose standing in for the VIO,
  ground-truth depth standing in for an RGB-D camera when ``use_depth``); the observation is what
  ``observation.observed_state`` takes from its output, exactly what the node graph passes on: the frame's own
  surface (``track_id`` 0; its depth back-projected, or the reconstruction head without depth) with the labels the
  probe gives this frame;
* association: every object the world-model runner infers an action for is matched to the true object (same scene,
  ``data.object_trajectories``) whose point centroid at step k is nearest to the perceived centroid, if it is closer
  than ``match_m``; the action of the true object's interval k−1 -> k (inside one action span) is the label;
* reference: a second runner observes the true objects' 64 surface points (label = class, ``instance`` = object id).

Result: purity / NMI over the matched pairs of each path, the codes they use, the share of the true objects' pairs
that got at least one matched code (``coverage``), the distance of matched centroids and the perceived against the
true centroid step (does the perceived object move as the true one does?). Prediction, over every object the runner
saw three times in a row (``rollout.OneStepCheck``, matched or not): ``latent_error_k1`` against
``copy_last_error_k1`` (and their ``one_step_improvement_vs_copy_last``), ``decoded_error_m`` against
``hold_still_error_m``; the same improvement on the medians (``one_step_improvement_median``: a few false objects,
e.g. a patch of wall labelled a pedestrian, have latents far from anything seen in training and dominate the means)
and over the objects matched to a true one (``one_step_improvement_matched``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.synth.scene import ACTION_NAMES
from genie4d_core.worldmodel.data import DataConfig, object_trajectories
from genie4d_core.worldmodel.evaluate import confusion, purity_nmi
from genie4d_core.worldmodel.perceived import PerceiveConfig, perceive_steps
from genie4d_core.worldmodel.rollout import WorldModelRunner

GT_OBS_DTYPE = np.dtype([("x", np.float32), ("y", np.float32), ("z", np.float32), ("label", np.uint32),
                         ("instance", np.uint32)])
"""The true objects' observation: ``observation.OBS_DTYPE`` plus the object id (each true object its own group)."""


@dataclass(frozen=True)
class PerceptionEvalConfig:
    """Which sequences and how perception is run."""

    preset: str = "tum-dynamic"
    seeds: tuple[int, ...] = (1000, 1001)
    duration_s: float = 30.0
    resolution_scale: float = 0.25
    """Rendered image scale (0.25 -> 160 x 120 for tum-dynamic: the semantic-4D model's training size)."""
    use_depth: bool = True
    """Give the semantic-4D runner the ground-truth depth (metric scale as with an RGB-D camera)."""
    match_m: float = 1.0
    """Largest perceived-to-true centroid distance of an association [m]."""
    max_points: int = 4000
    """Points the semantic-4D runner samples per reference."""
    reanchor_every: int = 10
    """Keyframes per semantic-4D reference."""


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _gt_observation(trajs: list, k: int) -> np.ndarray:
    pts = [o.points_m[k] for o in trajs]
    out = np.zeros(sum(len(p) for p in pts), GT_OBS_DTYPE)
    i = 0
    for o, p in zip(trajs, pts, strict=True):
        out["x"][i:i + len(p)], out["y"][i:i + len(p)], out["z"][i:i + len(p)] = p.T
        out["label"][i:i + len(p)] = o.class_id
        out["instance"][i:i + len(p)] = o.instance_id
        i += len(p)
    return out


class _Scorer:
    """Collects (code, true action) of the associated, pure pairs of one path."""

    def __init__(self) -> None:
        self.codes: list[int] = []
        self.actions: list[int] = []
        self.inferred = 0
        self.matched = 0
        self.dist_m: list[float] = []
        self.step_ratio: list[float] = []
        self.covered: set[tuple[int, int, int]] = set()
        self.checks: list[tuple[float, float, float, float]] = []

    def add(self, runner: WorldModelRunner, acts: list, trajs: list, k: int, match_m: float) -> None:
        cen_gt = np.stack([o.points_m[k].mean(axis=0) for o in trajs])
        prev_gt = np.stack([o.points_m[k - 1].mean(axis=0) for o in trajs])
        for a in acts:
            self.inferred += 1
            hist = runner.objects[a.object_id].history
            c = hist[-1].mean(axis=0)
            d = np.linalg.norm(cen_gt - c, axis=1)
            j = int(np.argmin(d))
            if a.one_step is not None:  # every object the runner predicted, matched to a true one or not
                c1 = a.one_step
                self.checks.append((c1.latent_error, c1.copy_last_error, c1.decoded_error_m, c1.hold_still_error_m,
                                    float(d[j] <= match_m)))
            if d[j] > match_m:
                continue
            self.matched += 1
            self.dist_m.append(float(d[j]))
            o = trajs[j]
            true_step = float(np.linalg.norm((cen_gt[j] - prev_gt[j])[:2]))
            if true_step > 0.05:  # moving: how much of the true step the perceived object made
                self.step_ratio.append(float(np.linalg.norm((c - hist[-2].mean(axis=0))[:2])) / true_step)
            if o.pure[k - 1]:
                self.codes.append(int(a.action))
                self.actions.append(int(o.action[k - 1]))
                self.covered.add((o.seed, o.instance_id, k))

    def metrics(self, n_true_pairs: int, n_codes: int) -> dict:
        m: dict = {"inferred_pairs": self.inferred, "matched_pairs": self.matched,
                   "scored_pairs": len(self.codes),
                   "coverage": len(self.covered) / max(n_true_pairs, 1),
                   "median_match_distance_m": float(np.median(self.dist_m)) if self.dist_m else None,
                   "median_step_ratio": float(np.median(self.step_ratio)) if self.step_ratio else None}
        ch = np.array(self.checks).reshape(-1, 5)
        e = ch.mean(axis=0) if len(ch) else np.full(5, np.nan)
        on = ch[ch[:, 4] > 0]  # the predictions of objects matched to a true one
        med = np.median(ch, axis=0) if len(ch) else np.full(5, np.nan)

        def improvement(lat: float, copy: float) -> float | None:
            return float(1.0 - lat / max(copy, 1e-12)) if np.isfinite(lat) else None

        m.update(one_step_pairs=len(ch), latent_error_k1=_num(e[0]), copy_last_error_k1=_num(e[1]),
                 one_step_improvement_vs_copy_last=improvement(e[0], e[1]),
                 decoded_error_m=_num(e[2]), hold_still_error_m=_num(e[3]),
                 one_step_improvement_median=improvement(med[0], med[1]), one_step_pairs_matched=len(on),
                 one_step_improvement_matched=improvement(*on[:, :2].mean(axis=0)) if len(on) else None)
        if self.codes:
            pur, nmi = purity_nmi(np.array(self.codes), np.array(self.actions))
            m.update(purity=pur, nmi=nmi, codes_used=len(set(self.codes)),
                     confusion_codes_x_actions=confusion(np.array(self.codes), np.array(self.actions),
                                                         n_codes).tolist())
        else:
            m.update(purity=None, nmi=None, codes_used=0, confusion_codes_x_actions=None)
        return m


def evaluate_on_perception(checkpoint: str | None = None, cfg: PerceptionEvalConfig | None = None,
                           runner_cfg: object | None = None, progress: bool = False) -> dict:
    """Run both paths over ``cfg.seeds`` (see the module docstring). checkpoint: the world model (None = the shipped
    one); runner_cfg: a ``semantic4d.infer.RunnerConfig`` (None = the shipped semantic-4D model, refiner as
    shipped, ``cfg.max_points`` / ``cfg.reanchor_every``). Returns ``{"perception": M, "ground_truth_points": M,
    "config": ..., "step_s": ..., "steps": N}``."""
    cfg = cfg or PerceptionEvalConfig()
    if not cfg.seeds or min(cfg.seeds) < 0 or cfg.duration_s <= 0 or cfg.match_m <= 0:
        raise ConfigError(f"perception evaluation: need seeds >= 0, duration_s > 0 and match_m > 0, got {cfg}")
    loaded = WorldModelRunner.from_checkpoint(checkpoint)  # loaded once; each path of each seed gets fresh state
    step_s = loaded.step_s
    n_codes = loaded.codebook_size
    per_path = {"perception": _Scorer(), "ground_truth_points": _Scorer()}
    n_true = 0
    steps = 0
    pcfg = PerceiveConfig(preset=cfg.preset, resolution_scale=cfg.resolution_scale, use_depth=cfg.use_depth,
                          max_points=cfg.max_points, reanchor_every=cfg.reanchor_every, match_m=cfg.match_m)
    for seed in cfg.seeds:
        trajs = object_trajectories(int(seed), DataConfig(preset=cfg.preset, seeds=(int(seed),),
                                                          duration_s=cfg.duration_s, step_s=step_s))
        if not trajs or len(trajs[0].t_s) < 2:
            raise ConfigError(f"perception evaluation: seed {seed} has no dynamic objects or under 2 steps")
        runners = {name: WorldModelRunner(loaded.model, step_s, loaded.n_points) for name in per_path}
        for k, obs_perceived in perceive_steps(int(seed), cfg.duration_s, step_s, pcfg, runner_cfg,
                                               f"world model on perception, seed {seed}" if progress else None):
            t = k * step_s
            for name, obs in (("perception", obs_perceived), ("ground_truth_points", _gt_observation(trajs, k))):
                acts = runners[name].observe(obs, t)
                if k > 0:
                    per_path[name].add(runners[name], acts, trajs, k, cfg.match_m)
            if k > 0:
                n_true += int(sum(bool(o.pure[k - 1]) for o in trajs))
            steps += 1
    return {name: s.metrics(n_true, n_codes) for name, s in per_path.items()} | {
        "config": asdict(cfg), "step_s": step_s, "steps": steps, "true_pure_pairs": n_true,
        "action_names": list(ACTION_NAMES)}


def summary_line(name: str, m: dict) -> str:
    """One printed line of a path's metrics (the CLI and the benchmark)."""
    imp = m.get("one_step_improvement_vs_copy_last")
    def pct(x: float | None) -> str:
        return "-" if x is None else f"{x:+.1%}"

    one = (f"1-step latent error {m['latent_error_k1']:.4g} vs copy-last {m['copy_last_error_k1']:.4g} "
           f"({pct(imp)} better; medians {pct(m['one_step_improvement_median'])}, matched objects "
           f"{pct(m['one_step_improvement_matched'])}) over {m['one_step_pairs']} predictions"
           if imp is not None else "no 1-step check")
    return (f"{name:>20}: purity {m['purity']}, NMI {m['nmi']}, codes used {m['codes_used']}, scored pairs "
            f"{m['scored_pairs']} (coverage {m['coverage']:.3f}), inferred {m['inferred_pairs']}, matched "
            f"{m['matched_pairs']}, median match distance {m['median_match_distance_m']} m, median step ratio "
            f"{m['median_step_ratio']}; {one}")
