"""Loop closure over the VIO's keyframes: ``vocabulary`` (binary ORB words, bags of words), ``database`` (inverted
file), ``pose_graph`` (4-DoF GTSAM pose graph), ``closure`` (:class:`LoopCloser`: detection, verification,
consistency, correction ``T_map_odom``), ``train`` (the shipped vocabulary's training)."""
from genie4d_core.slam.loop.closure import DEFAULT_VOCABULARY, LoopCloser, LoopClosureConfig, LoopEvent
from genie4d_core.slam.loop.database import PlaceDatabase
from genie4d_core.slam.loop.pose_graph import PoseGraph4Dof, relative_4dof, yaw_of
from genie4d_core.slam.loop.vocabulary import Vocabulary, bow_score, train_vocabulary

__all__ = ["DEFAULT_VOCABULARY", "LoopCloser", "LoopClosureConfig", "LoopEvent", "PlaceDatabase", "PoseGraph4Dof",
           "Vocabulary", "bow_score", "relative_4dof", "train_vocabulary", "yaw_of"]
