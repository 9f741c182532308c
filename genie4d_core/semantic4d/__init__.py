"""Semantic 4D perception (seed §3.2-3.3): frozen semantic encoder, St4RTrack-style pairwise pointmap model with
the Semantic Injection Adapter, confidence-weighted + semantic-consistency losses, training and APD/Chamfer
evaluation. ROS-free; CPU-sized by default.

Modules: ``encoders`` (``build_encoder``: dinov3 | efficientnet-lite0 | random-conv, ``FeatureCache``),
``model`` (``PairwiseModel``, ``SemanticInjectionAdapter``), ``losses`` (``conf_regression``,
``semantic_consistency``, ``pair_loss``), ``data`` (``SequenceFrames``: dense ground truth of frame pairs,
``PairSampler``), ``train`` (``train``, ``preset_config``, ``load_checkpoint``), ``evaluate`` (``apd_metrics``,
``chamfer``, ``klt_tracks``, ``evaluate_semantic4d`` and the ``genie4d eval all`` stages), ``refiner``
(``Refiner``, ``load_refiner``, DDPM schedule, K-step DDIM sampler), ``refiner_train`` (``train_refiner``,
``export_refiner``), ``labels`` (label probe on the frozen features), ``infer`` (``Semantic4DRunner``: keyframes ->
4D points, used by the ROS node). Shipped checkpoints:
``checkpoints/`` (see its README). Heavy imports (torch) happen when a submodule is imported.
"""
