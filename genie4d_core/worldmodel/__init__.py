"""Object-centric latent-action world model (issue #9), ROS-free.

State: the 4D points of each dynamic object (cyclist / pedestrian) at a time step, in the odom/world frame. One
object at one step is encoded into a latent ``z`` of ``n_tokens`` tokens (a pose token + shape tokens); the
latent-action model quantises (z_t, z_{t+1}) into one of 8 codes; a small space-time transformer g(z_{t-1}, z_t, a_t)
predicts z_{t+1} (AdaLN action conditioning), trained with ``‖g − sg[z_{t+1}]‖² + β·SIGReg(z)`` (no EMA target); a
decoder maps a latent back to a point set so rollouts can be published as points.

Modules: ``data`` (object point trajectories + true actions from the synthetic worlds), ``sigreg`` (Epps–Pulley
SIGReg), ``vq`` (8-entry codebook), ``model`` (encoder, latent-action model, predictor, decoder), ``train``
(``genie4d train world-model``), ``evaluate`` (``genie4d eval world-model``, suite stage), ``rollout`` (the runtime
API used by the ROS ``world_model`` node).
"""
