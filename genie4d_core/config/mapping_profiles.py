"""Named mapping presets (``genie4d map --profile``): the dense-BA and mapper settings each profile sets, as
overrides of :class:`~genie4d_core.slam.dense_ba.DenseBAConfig` and
:class:`~genie4d_core.slam.gaussians.mapper.MapperConfig` fields. Kept free of heavy imports (no torch, no OpenCV),
so that ``--help`` stays fast; :func:`genie4d_core.slam.mapping.profile_config` builds the configs.

- ``quality``: the best map found — full-resolution flow sampled on the BA's 1/8 grid, 3 Gauss–Newton iterations,
  one on-line step per keyframe, seeding checked against a render. Synthetic EuRoC benchmark, seed 0, 30 s:
  26.5 dB, depth AbsRel 0.0496 at 0.75 s per keyframe.
- ``realtime``: the on-line part (dense BA + seeding) within the keyframe interval on a 2-core CPU — full-resolution
  flow from a cheaper DIS call (no variational refinement, 12 gradient-descent iterations per patch), the older →
  newer flow of the co-visibility pairs at half resolution, one Gauss–Newton iteration, no on-line optimisation step
  (the final refinement fits the map) and a z-buffer of the Gaussian centres for seeding: 25.95 dB, AbsRel 0.0491 at
  0.21 s against a 0.258 s keyframe interval.
- ``online``: the ``vigs_slam`` node's map (``map.profile``): ``realtime`` with the flow at half resolution, so
  that the dense BA takes ~0.17 s of a mapped keyframe on one thread and leaves the rest of the interval to the
  background steps, and one on-line step per keyframe. Scored by ``benchmarks/bench_map_node.py``.

How they were chosen: ``docs/experiments/mapping_trials.md``.
"""
from __future__ import annotations

MAPPING_PROFILES: dict[str, dict[str, dict[str, object]]] = {
    "quality": {"dense_ba": {"flow_downscale": 1, "iterations": 3, "dis_refine_iters": None, "dis_grad_iters": None,
                             "covis_flow_downscale": None},
                "mapper": {"iters_per_keyframe": 1, "seed_visibility": "render"}},
    "realtime": {"dense_ba": {"flow_downscale": 1, "iterations": 1, "dis_refine_iters": 0, "dis_grad_iters": 12,
                              "covis_flow_downscale": 2},
                 "mapper": {"iters_per_keyframe": 0, "seed_visibility": "points"}},
    "online": {"dense_ba": {"flow_downscale": 2, "iterations": 1, "dis_refine_iters": 0, "dis_grad_iters": 12,
                            "covis_flow_downscale": 2},
               "mapper": {"iters_per_keyframe": 1, "seed_visibility": "points"}},
}
"""Profile name -> {"dense_ba": DenseBAConfig field overrides, "mapper": MapperConfig field overrides}."""
